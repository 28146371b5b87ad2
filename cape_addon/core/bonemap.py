"""Automatic bone maps from SMPL joints to an armature's bone names (pure Python)."""
from __future__ import annotations

import re

#: Joints a dressing needs: the 14 conditioning joints plus Pelvis, the reference for the hips
#: and Spine1 (their SMPL parent).
REFERENCE_JOINT = "Pelvis"

_SIDE_WORDS = {"L": ("l", "left"), "R": ("r", "right")}

#: The bone that drives each SMPL joint in MakeHuman / MPFB rigs (and anny's, derived from them);
#: ``.R`` mirrors ``.L``.
MPFB_BONES = {
    "Pelvis": "root", "L_Hip": "upperleg01.L", "L_Knee": "lowerleg01.L", "L_Ankle": "foot.L", "L_Foot": "toe1-1.L",
    "Spine1": "spine04", "Spine2": "spine03", "Spine3": "spine01", "Neck": "neck01", "Head": "head",
    "L_Collar": "clavicle.L", "L_Shoulder": "upperarm01.L", "L_Elbow": "lowerarm01.L", "L_Wrist": "wrist.L",
    "L_Hand": "finger3-1.L",
}
for _j, _b in list(MPFB_BONES.items()):
    if _j.startswith("L_"):
        MPFB_BONES["R_" + _j[2:]] = _b[:-2] + ".R"
_PREFIXES = ("m_avg_", "f_avg_", "smpl_", "smplx_", "mixamorig:", "mixamorig_", "def-", "def_")


def normalise(name: str) -> str:
    n = name.lower()
    for p in _PREFIXES:
        if n.startswith(p):
            n = n[len(p):]
    return re.sub(r"[\s_.\-:]", "", n)


def _candidates(joint: str) -> list[str]:
    """Normalised spellings of an SMPL joint, most specific first."""
    if joint[:2] in ("L_", "R_"):
        side, base = joint[0], joint[2:]
        b = base.lower()
        return [c for w in _SIDE_WORDS[side] for c in (w + b, b + w)]
    return [joint.lower()]


def auto_bone_map(bone_names: list[str], joints: list[str]) -> dict[str, str]:
    """Map SMPL joint names to bones by name: SMPL spellings (``L_Hip``, ``m_avg_L_Hip``,
    ``f_avg_L_Hip``), SMPL-X (``left_hip``, ``pelvis``), Blender-style sides (``hip.L``), and
    MakeHuman / MPFB rigs (``upperleg01.L``; recognised when most of their bones are there).
    Joints with no confident match are left out (the UI lets the user pick them)."""
    names = set(bone_names)
    mpfb = [j for j in joints if MPFB_BONES.get(j) in names]
    if len(mpfb) >= 0.8 * len(joints):
        return {j: MPFB_BONES[j] for j in mpfb}
    norm = {}
    for b in bone_names:
        norm.setdefault(normalise(b), b)
    out = {}
    for j in joints:
        for c in _candidates(j):
            if c in norm and norm[c] not in out.values():
                out[j] = norm[c]
                break
    return out


def required_joints(condition_joints: list[str]) -> list[str]:
    """Joints a bone map must cover: Pelvis first, then the bundle's conditioning joints."""
    return [REFERENCE_JOINT] + [j for j in condition_joints if j != REFERENCE_JOINT]

