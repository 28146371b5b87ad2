#!/usr/bin/env python3
"""Convert a BVH motion-capture clip into an SMPL-style pose file (numpy only, no bpy).

    python scripts/bvh_to_posefile.py IN.bvh OUT.npz [--start S] [--duration D] [--fps 30]
        [--unit-scale M] [--body BODY.npz] [--facing +z] [--source TEXT] [-q | -v]

The pose file is the AMASS layout that the add-on's **Import Pose File** and
``scripts/bake_anim.py --pose-file`` read (:mod:`cape_addon.core.posefile`):

* ``poses`` (F, 72) float64, radians: axis-angle per SMPL joint (SMPL order, the root's
  orientation first), each relative to its parent, about the axes of the SMPL frame (Y up, the
  rest body faces +Z, +X is its left); all zeros is SMPL's T-pose;
* ``trans`` (F, 3) float64, metres, SMPL frame: the root translation as AMASS has it (the pelvis
  joint sits at ``trans + J_pelvis_rest``); the first frame is above the origin and the clip's
  lowest foot joint at the rest body's foot height (on the floor);
* ``mocap_framerate`` () float64, frames/s; ``gender`` "neutral"; ``source`` the provenance text.

Retargeting. The BVH's joints are matched to the 24 SMPL joints by name and structure
(:func:`map_joints`: the CMU conversions, Mixamo and similar rigs). Per frame the BVH's global
joint rotations ``G_b`` come from forward kinematics from its rest pose (all channels zero),
which need not be SMPL's T-pose (legs splayed, arms down, ...): per SMPL joint a fixed rest
correction ``C`` (the smallest rotation taking the SMPL rest bone onto the BVH rest bone, world
axes) makes the SMPL joint's global rotation ``G_s = G_b C`` point each SMPL bone where the BVH
bone points; the SMPL local rotations are ``G_s(parent)^T G_s``. BVH joints between mapped ones
(CMU's LHipJoint, lowerneck, ...) fold into their children; joints past them (fingers, toe ends)
are ignored. A knee or elbow whose rest frame is twisted about the limb against SMPL's is
untwisted (one angle per limb for the whole clip) so that it bends about SMPL's hinge axis. The
clip is then cut (``--start``, ``--duration``) and resampled to ``--fps`` (rotations by slerp,
translation linearly: :func:`cape_addon.core.posefile.resample`).

The BVH is taken as Y up; ``--facing`` is the axis its rest skeleton faces (CMU: +z). Root
translation is scaled by ``--unit-scale`` metres per BVH unit, by default the ratio of the rest
body's leg length (hip-knee-ankle) to the BVH's. The SMPL rest joints are the default body's
(``models/cape-anny-default/body.npz``) unless ``--body`` names another body asset.

Bad input (not a BVH, no frames, joints missing for the SMPL mapping, a start or duration
outside the clip, an output that cannot be written) ends with one line
``bvh_to_posefile: error: ...`` on stderr and exit code 1 (as bake_anim.py), and nothing written; the output is
written under a temporary name, read back with the add-on's pose-file reader and only then
renamed into place. Progress goes to stderr through :mod:`logging` (logger
``cape.scripts.bvh_to_posefile``), one summary line to stdout.
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from dataclasses import dataclass, field

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
from cape_addon.core.atomic import replaced, why_not_writable  # noqa: E402
from cape_addon.core.body import (SMPL_JOINT_NAMES, SMPL_PARENTS, Body, forward_kinematics,  # noqa: E402
                                  posed_joint_positions)
from cape_addon.core.errors import CapeError  # noqa: E402
from cape_addon.core.fit import CHAIN_CHILD  # noqa: E402
from cape_addon.core.npzio import save_npz  # noqa: E402
from cape_addon.core.posefile import PoseSequence, read_pose_file, resample  # noqa: E402
from cape_addon.core.rotations import (axis_angle_to_matrix, change_of_frame, matrix_to_axis_angle,  # noqa: E402
                                       rotation_between)

log = logging.getLogger("cape.scripts.bvh_to_posefile")

DEFAULT_BODY = os.path.join(ROOT, "models", "cape-anny-default", "body.npz")
#: rotation (about Y) taking the BVH's facing axis onto SMPL's +Z
FACING = {
    "+z": np.eye(3),
    "-z": np.diag([-1.0, 1.0, -1.0]),
    "+x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
}
#: (upper joint, hinge joint, the SMPL axis it bends about with a positive angle): +x at a knee
#: folds the shin backwards, -y at L_Elbow / +y at R_Elbow flexes the elbow
HINGES = (("L_Hip", "L_Knee", (1.0, 0.0, 0.0)), ("R_Hip", "R_Knee", (1.0, 0.0, 0.0)),
          ("L_Shoulder", "L_Elbow", (0.0, -1.0, 0.0)), ("R_Shoulder", "R_Elbow", (0.0, 1.0, 0.0)))
#: a hinge that bends less than this (root mean square over the clip) says nothing of its axis
HINGE_MIN_BEND = np.radians(10.0)
CHANNELS = {f"{axis}{kind}" for axis in "XYZ" for kind in ("position", "rotation")}
#: BVH joint names per SMPL limb joint ({S}: Left/Right, {s}: l/r, {side}: L/R; any "prefix:"
#: namespace is dropped first, the match ignores case)
KNEE_NAMES = ("{S}Leg", "{S}Knee", "{s}tibia", "{S}Shin", "{S}LowLeg", "{S}_?Calf", r"shin\.{side}")
ELBOW_NAMES = ("{S}ForeArm", "{S}Elbow", "{s}radius", "{S}LowArm", "{S}_?Forearm", r"forearm\.{side}")
HAND_NAMES = ("{S}FingerBase", "{s}hand", "{S}HandIndex1", "{S}Fingers", "{side}Fingers")
HEAD_NAMES = ("Head",)


class BvhError(CapeError):
    """The BVH (or an option) cannot be converted; the message says why, in one line."""


# ---------------------------------------------------------------------------------- reading

@dataclass
class Bvh:
    """A parsed BVH: J joints (parents precede children), C channels, F frames."""

    path: str
    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)  # -1 for the root
    offsets: list[np.ndarray] = field(default_factory=list)  # (3,) each, BVH units
    channels: list[list[str]] = field(default_factory=list)  # per joint, e.g. ["Zrotation", ...]
    motion: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (F, C) units, degrees
    frame_time: float = 1.0 / 30.0  # seconds

    @property
    def fps(self) -> float:
        """Frames/s: 1 / frame time, snapped to a whole number within 0.01 % (BVH files round
        the frame time: CMU's ".0083333" is 120 fps, not 120.0005)."""
        fps = 1.0 / self.frame_time
        whole = round(fps)
        return float(whole) if whole > 0 and abs(fps - whole) <= 1e-4 * fps else fps

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return (len(self.motion) - 1) / self.fps

    @property
    def children(self) -> list[list[int]]:
        ch: list[list[int]] = [[] for _ in self.names]
        for i, p in enumerate(self.parents):
            if p >= 0:
                ch[p].append(i)
        return ch

    def ancestors(self, j: int) -> list[int]:
        """``j``'s parent, grandparent, ... up to the root."""
        out = []
        while self.parents[j] >= 0:
            j = self.parents[j]
            out.append(j)
        return out


_END, _NOTHING = -2, -1  # in _parse_hierarchy: an End Site's block, no block pending


def _parse_hierarchy(tok: list[str], where: str) -> Bvh:
    """The joints of a HIERARCHY section, given as whitespace-separated tokens."""
    b = Bvh(where)
    stack: list[int] = []  # open blocks: a joint's index, or _END
    pending, i = _NOTHING, 1  # what the next "{" opens
    try:
        while i < len(tok):
            t, top = tok[i], (stack[-1] if stack else _NOTHING)
            if t in ("ROOT", "JOINT"):
                if (t == "ROOT" and (stack or b.names)) or (t == "JOINT" and top < 0):
                    raise BvhError(f"{where}: unexpected {t} {tok[i + 1]} (one ROOT, its JOINTs inside it)")
                b.names.append(tok[i + 1])
                b.parents.append(top)
                b.offsets.append(np.zeros(3))
                b.channels.append([])
                pending, i = len(b.names) - 1, i + 2
            elif t.lower() == "end" and tok[i + 1].lower() == "site" and top >= 0:
                pending, i = _END, i + 2
            elif t == "{" and pending != _NOTHING:
                stack.append(pending)
                pending, i = _NOTHING, i + 1
            elif t == "}" and stack:
                stack.pop()
                i += 1
            elif t == "OFFSET" and stack:
                offset = np.array([float(x) for x in tok[i + 1:i + 4]])
                if top >= 0:
                    b.offsets[top] = offset
                i += 4
            elif t == "CHANNELS" and top >= 0:
                n = int(tok[i + 1])
                names = tok[i + 2:i + 2 + n]
                if len(names) != n or not set(names) <= CHANNELS:
                    raise BvhError(f"{where}: joint {b.names[top]}: bad CHANNELS {' '.join(names)!r}")
                b.channels[top] = names
                i += 2 + n
            else:
                raise BvhError(f"{where}: unexpected {t!r} in the HIERARCHY (token {i + 1})")
    except (IndexError, ValueError) as exc:
        if isinstance(exc, BvhError):
            raise
        raise BvhError(f"{where}: the HIERARCHY is cut short or holds a bad number near token {i + 1}") from None
    if stack or not b.names:
        raise BvhError(f"{where}: the HIERARCHY has {'no joints' if not b.names else 'unbalanced braces'}")
    return b


def _parse_motion(text: str, n_channels: int, where: str) -> tuple[np.ndarray, float]:
    """(F, C) channel values and the frame time (s) of a MOTION section's text."""
    m = re.match(r"\s*Frames:\s*(\S+)\s+Frame\s+Time:\s*(\S+)", text, flags=re.I)
    if not m:
        raise BvhError(f"{where}: the MOTION section lacks its 'Frames:' and 'Frame Time:' lines")
    try:
        n, frame_time = int(m.group(1)), float(m.group(2))
    except ValueError:
        raise BvhError(f"{where}: bad 'Frames: {m.group(1)}' or 'Frame Time: {m.group(2)}'") from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{where}: 'Frame Time: {m.group(2)}' must be a positive number of seconds")
    try:
        vals = np.array(text[m.end():].split(), dtype=np.float64)
    except ValueError as exc:
        raise BvhError(f"{where}: the MOTION data holds something other than numbers ({exc})") from None
    if n <= 0 or vals.size == 0:
        raise BvhError(f"{where}: no frames (Frames: {n}, {vals.size} values)")
    if n_channels == 0:
        raise BvhError(f"{where}: the skeleton has no CHANNELS to animate")
    if vals.size != n * n_channels:
        raise BvhError(f"{where}: 'Frames: {n}' of {n_channels} channels needs {n * n_channels} values, "
                       f"the file holds {vals.size}")
    if not np.isfinite(vals).all():
        raise BvhError(f"{where}: the MOTION data holds NaN or infinity")
    return vals.reshape(n, n_channels), frame_time


def read_bvh(path: str) -> Bvh:
    """Parse a BVH file; raises :class:`BvhError` saying what is wrong with it."""
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError as exc:
        raise BvhError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    m = re.search(r"^\s*MOTION\s*$", text, flags=re.M)
    head, motion = (text, "") if m is None else (text[:m.start()], text[m.end():])
    tok = head.lstrip("\ufeff").split()
    if not tok or tok[0].upper() != "HIERARCHY":
        raise BvhError(f"{path}: not a BVH file (it does not start with HIERARCHY)")
    b = _parse_hierarchy(tok, path)
    if m is None:
        raise BvhError(f"{path}: no MOTION section (no frames)")
    b.motion, b.frame_time = _parse_motion(motion, sum(len(c) for c in b.channels), path)
    return b


# ------------------------------------------------------------------------- BVH kinematics

def local_transforms(b: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """(F, J, 3, 3) local rotations and (F, J, 3) local translations (offset + position
    channels, BVH units) of every frame; the channels' order is the order the rotations
    multiply (``ZXY``: R = Rz Rx Ry), degrees."""
    F, J = len(b.motion), len(b.names)
    R = np.tile(np.eye(3), (F, J, 1, 1))
    T = np.tile(np.stack(b.offsets)[None], (F, 1, 1))
    col = 0
    for j, chans in enumerate(b.channels):
        for c in chans:
            k = "XYZ".index(c[0].upper())
            if c[1:] == "rotation":
                R[:, j] = R[:, j] @ axis_angle_to_matrix(np.radians(b.motion[:, col])[:, None] * np.eye(3)[k])
            else:
                T[:, j, k] += b.motion[:, col]
            col += 1
    return R, T


def bvh_forward_kinematics(b: Bvh, R: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, J, 3, 3) global rotations and (F, J, 3) joint positions (BVH units, BVH axes) from
    :func:`local_transforms`'s output."""
    G = np.empty_like(R)
    P = np.empty_like(T)
    for j, p in enumerate(b.parents):
        if p < 0:
            G[:, j], P[:, j] = R[:, j], T[:, j]
        else:
            G[:, j] = G[:, p] @ R[:, j]
            P[:, j] = P[:, p] + np.einsum("fab,fb->fa", G[:, p], T[:, j])
    return G, P


def rest_positions(b: Bvh) -> np.ndarray:
    """(J, 3) joint positions of the BVH's rest pose (all channels zero), BVH units and axes."""
    P = np.zeros((len(b.names), 3))
    for j, p in enumerate(b.parents):
        P[j] = b.offsets[j] if p < 0 else P[p] + b.offsets[j]
    return P


# --------------------------------------------------------------------------- joint mapping

def _find(b: Bvh, patterns, side: str, among=None) -> int | None:
    """The first joint (of ``among``, default all) whose name, namespace dropped, matches one
    of ``patterns`` (tried in order) for ``side`` "L" or "R"."""
    S, s = ("Left", "l") if side == "L" else ("Right", "r")
    idx = range(len(b.names)) if among is None else among
    for pat in patterns:
        rx = pat.format(S=S, s=s, side=side)
        for i in idx:
            if re.fullmatch(rx, b.names[i].rsplit(":", 1)[-1], flags=re.I):
                return i
    return None


def _longest_child(b: Bvh, j: int, prefer=(), side: str = "L") -> int | None:
    """``j``'s child named like ``prefer``, else the one with the longest chain below it."""
    ch = b.children[j]
    if not ch:
        return None
    k = _find(b, prefer, side, ch) if prefer else None
    if k is not None:
        return k

    def depth(c):
        return 1 + max((depth(x) for x in b.children[c]), default=0)
    return max(ch, key=depth)


def _names_tried(patterns, side: str) -> str:
    S, s = ("Left", "l") if side == "L" else ("Right", "r")
    return "/".join(p.format(S=S, s=s, side=side).replace("_?", "").replace("\\", "") for p in patterns)


def _map_limbs(b: Bvh, m: dict[str, int], missing: list[str]) -> None:
    """Legs and arms of both sides into ``m``; what cannot be found into ``missing``."""
    for side in ("L", "R"):
        knee, elbow = _find(b, KNEE_NAMES, side), _find(b, ELBOW_NAMES, side)
        if knee is None:
            missing.append(f"{side}_Knee (no joint named like {_names_tried(KNEE_NAMES, side)})")
        elif b.parents[knee] <= 0 or _longest_child(b, knee) is None:
            missing.append(f"{side}_Hip/{side}_Ankle (the knee {b.names[knee]} needs a parent below the root and a child)")
        else:
            m[f"{side}_Knee"], m[f"{side}_Hip"] = knee, b.parents[knee]
            m[f"{side}_Ankle"] = _longest_child(b, knee)
            m[f"{side}_Foot"] = _longest_child(b, m[f"{side}_Ankle"]) or m[f"{side}_Ankle"]
        if elbow is None:
            missing.append(f"{side}_Elbow (no joint named like {_names_tried(ELBOW_NAMES, side)})")
        elif b.parents[elbow] <= 0 or b.parents[b.parents[elbow]] < 0 or _longest_child(b, elbow) is None:
            missing.append(f"{side}_Shoulder/{side}_Collar/{side}_Wrist (the elbow {b.names[elbow]} needs a "
                           "shoulder and a collar above it and a wrist below)")
        else:
            m[f"{side}_Elbow"], m[f"{side}_Shoulder"] = elbow, b.parents[elbow]
            m[f"{side}_Collar"] = b.parents[m[f"{side}_Shoulder"]]
            m[f"{side}_Wrist"] = _longest_child(b, elbow)
            hand = _longest_child(b, m[f"{side}_Wrist"], HAND_NAMES, side)
            m[f"{side}_Hand"] = m[f"{side}_Wrist"] if hand is None else hand  # no hand joint: moves with the wrist


def _map_trunk(b: Bvh, m: dict[str, int], missing: list[str]) -> None:
    """Pelvis (where the legs meet), Spine1-3 (the chain up to where the collars meet), Neck
    and Head into ``m``; needs the limbs mapped."""
    def meet(x, y):  # the lowest joint both hang from (or are)
        up = [y] + b.ancestors(y)
        return next(j for j in [x] + b.ancestors(x) if j in up)

    m["Pelvis"] = meet(m["L_Hip"], m["R_Hip"])
    chest = meet(m["L_Collar"], m["R_Collar"])
    if m["Pelvis"] not in b.ancestors(chest):
        missing.append(f"Spine1/Spine2/Spine3 (no joints between the pelvis {b.names[m['Pelvis']]} and the "
                       f"joint the collars hang from, {b.names[chest]})")
        return
    spine = list(reversed([chest] + b.ancestors(chest)))
    spine = spine[spine.index(m["Pelvis"]) + 1:]  # pelvis excluded, chest last
    # the lowest, a middle one and the chest; a shorter spine maps a BVH joint twice (the upper
    # SMPL joint then stays at rest relative to the lower)
    m["Spine1"], m["Spine3"] = spine[0], spine[-1]
    m["Spine2"] = spine[len(spine) // 2] if len(spine) >= 3 else spine[0]
    head = _find(b, HEAD_NAMES, "L")
    if head is None or chest not in b.ancestors(head):
        missing.append("Head (no joint named Head above the chest)" if head is None else
                       f"Head (the joint {b.names[head]} does not hang from the chest {b.names[chest]})")
        return
    m["Head"] = head
    # neck: the highest joint between the chest and the head that has a length (CMU's
    # 'lowerneck' sits at the chest)
    rest = rest_positions(b)
    between = [j for j in reversed(b.ancestors(head)) if chest in b.ancestors(j)]  # below the chest
    lengthy = [j for j in between if np.linalg.norm(rest[j] - rest[chest]) > 1e-6]
    m["Neck"] = lengthy[0] if lengthy else (between[-1] if between else chest)


def map_joints(b: Bvh) -> dict[str, int]:
    """SMPL joint name -> BVH joint index, by names and the hierarchy. Raises
    :class:`BvhError` naming every SMPL joint it cannot find and the BVH's joints."""
    m: dict[str, int] = {}
    missing: list[str] = []
    _map_limbs(b, m, missing)
    if not missing:
        _map_trunk(b, m, missing)
    if missing:
        raise BvhError(f"{b.path}: cannot map SMPL's joints: {'; '.join(missing)}. The BVH's joints: "
                       + ", ".join(b.names))
    return m


# ------------------------------------------------------------------------------ retargeting

def _subtree(j: int) -> list[int]:
    """SMPL joint ``j`` and every joint below it."""
    out = [j]
    for k, p in enumerate(SMPL_PARENTS):
        if p in out:
            out.append(k)
    return out


def local_rotations(Gs: np.ndarray) -> np.ndarray:
    """(F, 24, 3, 3) SMPL local rotations from (F, 24, 3, 3) global ones."""
    L = np.empty_like(Gs)
    for j, p in enumerate(SMPL_PARENTS):
        L[:, j] = Gs[:, j] if p < 0 else np.swapaxes(Gs[:, p], -1, -2) @ Gs[:, j]
    return L


def rest_corrections(mapping: dict[str, int], rest: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """(24, 3, 3) per SMPL joint its global rotation in the BVH's rest pose: the rotation that
    lays its rest bone (to its chain child, ``rest_joints`` (24, 3) metres) along the mapped BVH
    bone (``rest`` (J, 3), SMPL axes), its parent's correction followed by the smallest turn that
    is left (so a limb turned as a whole at the shoulder or hip is turned as a whole, feet and
    hands not rolled about their bones). The pelvis and the head keep the identity (the BVH's
    head at rest faces forward, whatever the neck's lean); hands, feet and zero-length BVH bones
    take their parent's."""
    C = np.tile(np.eye(3), (24, 1, 1))
    scale = np.linalg.norm(rest, axis=1).max()
    for j, name in enumerate(SMPL_JOINT_NAMES):
        if name in ("Pelvis", "Head"):
            continue
        child, Cp = CHAIN_CHILD.get(name), C[SMPL_PARENTS[j]]
        b_dir = 0.0 if child is None else rest[mapping[child]] - rest[mapping[name]]
        if child is None or np.linalg.norm(b_dir) <= 1e-6 * scale:  # CMU's lhand, a foot mapped onto its ankle
            C[j] = Cp
        else:
            C[j] = rotation_between(Cp @ (rest_joints[SMPL_JOINT_NAMES.index(child)] - rest_joints[j]), b_dir) @ Cp
    return C


def straighten_hinges(Gs: np.ndarray, rest_joints: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    """Twist each limb about its upper bone, by one angle for the whole clip, so that its knee or
    elbow bends about SMPL's hinge axis (:data:`HINGES`; a BVH limb's rest frame may be twisted
    against SMPL's: CMU's elbow by about 30 degrees). ``Gs`` (F, 24, 3, 3) global rotations;
    returns them twisted and {upper joint: twist, degrees}. The upper bone keeps its direction,
    and so do the bones below it where the rest limb is straight (SMPL's T-pose nearly is)."""
    L = local_rotations(Gs)
    twists = {}
    for upper, lower, target in HINGES:
        u, l_ = SMPL_JOINT_NAMES.index(upper), SMPL_JOINT_NAMES.index(lower)
        aa = matrix_to_axis_angle(L[:, l_])
        M = aa.T @ aa
        if np.trace(M) / len(aa) < HINGE_MIN_BEND ** 2:  # hardly bends: nothing to learn from
            continue
        e = np.linalg.eigh(M)[1][:, -1]
        e *= np.sign(np.sum(aa @ e)) or 1.0  # the axis the joint bends about, positive angles
        a = rest_joints[l_] - rest_joints[u]
        a /= np.linalg.norm(a)
        t = np.asarray(target, dtype=np.float64)
        e_p, t_p = e - a * (a @ e), t - a * (a @ t)
        if np.linalg.norm(e_p) < 1e-6 or np.linalg.norm(t_p) < 1e-6:
            continue
        phi = np.arctan2(a @ np.cross(t_p, e_p), t_p @ e_p)  # signed angle t_p -> e_p about a
        # every SMPL joint's rest frame is the world's, so one world-axes twist serves the upper
        # joint and all below it: the hinge's local rotation is conjugated, the twist lands at
        # the upper joint
        Tw = axis_angle_to_matrix(a * phi)
        for d in _subtree(u):
            Gs[:, d] = Gs[:, d] @ Tw
        twists[upper] = float(np.degrees(phi))
    return Gs, twists


def leg_scale(rest: np.ndarray, mapping: dict[str, int], rest_joints: np.ndarray) -> float:
    """Metres per BVH unit that give the BVH's rest legs (hip-knee-ankle, both sides) the length
    of the SMPL body's (``rest`` (J, 3) BVH units, ``rest_joints`` (24, 3) metres)."""
    def leg(pos, idx):
        return sum(np.linalg.norm(pos[idx[f"{s}_{a}"]] - pos[idx[f"{s}_{b}"]])
                   for s in "LR" for a, b in (("Hip", "Knee"), ("Knee", "Ankle")))
    bvh_leg = leg(rest, mapping)
    if bvh_leg <= 0:
        raise BvhError("the BVH's rest legs have no length: give --unit-scale")
    return float(leg(rest_joints, {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}) / bvh_leg)


def retarget(b: Bvh, rest_joints: np.ndarray, facing: str = "+z") -> tuple[np.ndarray, np.ndarray, dict]:
    """Every BVH frame onto SMPL's joints, at the BVH's frame rate.

    Args:
        b: the parsed BVH (F frames).
        rest_joints: (24, 3) SMPL rest joints, metres, SMPL frame.
        facing: the axis the BVH's rest skeleton faces (a key of :data:`FACING`).
    Returns:
        (F, 24, 3, 3) SMPL local rotations, (F, 3) pelvis positions (BVH units, SMPL axes) and
        info: {"mapping": {SMPL joint: BVH joint}, "twists", "unit_scale_from_legs"}.
    """
    mapping = map_joints(b)
    A = FACING[facing]
    G, P = bvh_forward_kinematics(b, *local_transforms(b))
    rest = rest_positions(b) @ A.T
    C = rest_corrections(mapping, rest, rest_joints)
    # at rest every BVH joint's global rotation is the identity: A G_b A^T C is C there
    Gs = change_of_frame(G[:, [mapping[k] for k in SMPL_JOINT_NAMES]], A) @ C
    Gs, twists = straighten_hinges(Gs, rest_joints)
    info = {"mapping": {k: b.names[mapping[k]] for k in SMPL_JOINT_NAMES}, "twists": twists,
            "unit_scale_from_legs": leg_scale(rest, mapping, rest_joints)}
    return local_rotations(Gs), P[:, mapping["Pelvis"]] @ A.T, info


def check_window(b: Bvh, start: float, duration: float | None, fps: float) -> float:
    """Refuse a start (s) or duration (s) outside the clip (by more than a frame: a clip's length
    as printed is rounded), or a frame rate outside (0, 1000]. Returns the start, within the clip."""
    if not (np.isfinite(fps) and 0 < fps <= 1000):
        raise BvhError(f"--fps {fps:g} must be in (0, 1000] frames/s")
    clip = f"{os.path.basename(b.path)} runs 0 to {b.duration:.3f} s ({len(b.motion)} frames at {b.fps:.4g} fps)"
    if not (np.isfinite(start) and 0 <= start <= b.duration + b.frame_time):
        raise BvhError(f"--start {start:g} s lies outside the clip: {clip}")
    if duration is not None:
        if not (np.isfinite(duration) and duration > 0):
            raise BvhError(f"--duration {duration:g} s must be a positive number of seconds")
        if start + duration > b.duration + b.frame_time:  # a frame's grace for a rounded length
            raise BvhError(f"--start {start:g} s + --duration {duration:g} s runs past the clip's end: {clip}")
    return min(start, b.duration)


def floor_offset(poses: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray) -> float:
    """Metres to add to ``trans[:, 1]`` so that the lowest foot or ankle joint over the clip is at
    the rest body's foot height (``poses`` (n, 72) radians, ``trans`` (n, 3) metres)."""
    R = axis_angle_to_matrix(poses.reshape(len(poses), 24, 3))
    X = posed_joint_positions(rest_joints, forward_kinematics(rest_joints, np.array(SMPL_PARENTS), R)) + trans[:, None]
    feet = [SMPL_JOINT_NAMES.index(k) for k in ("L_Foot", "R_Foot", "L_Ankle", "R_Ankle")]
    return float(rest_joints[feet[0], 1] - X[:, feet, 1].min())


def convert(b: Bvh, rest_joints: np.ndarray, start: float = 0.0, duration: float | None = None,
            fps: float = 30.0, unit_scale: float | None = None, facing: str = "+z") -> tuple[PoseSequence, dict]:
    """The BVH as a pose sequence.

    Args:
        b: the parsed BVH.
        rest_joints: (24, 3) SMPL rest joints, metres, SMPL frame.
        start, duration: seconds into the clip and seconds to keep (None: to its end).
        fps: output frame rate, frames/s.
        unit_scale: metres per BVH unit (None: :func:`leg_scale`).
        facing: the axis the BVH's rest skeleton faces.
    Returns:
        the sequence (poses (n, 72) radians, trans (n, 3) metres, fps) and info (the joint map,
        the hinge twists, the unit scale, the BVH's frame rate).
    """
    start = check_window(b, start, duration, fps)
    if unit_scale is not None and not (np.isfinite(unit_scale) and unit_scale > 0):
        raise BvhError(f"--unit-scale {unit_scale:g} must be a positive number of metres per BVH unit")
    L, pelvis, info = retarget(b, rest_joints, facing)
    scale = info["unit_scale_from_legs"] if unit_scale is None else unit_scale
    F = len(L)
    src = PoseSequence(matrix_to_axis_angle(L).reshape(F, 72), pelvis * scale - rest_joints[0], b.fps, b.path)
    seq = resample(src, fps, start, duration)
    seq.trans[:, [0, 2]] -= seq.trans[0, [0, 2]]  # the first frame above the origin
    seq.trans[:, 1] += floor_offset(seq.poses, seq.trans, rest_joints)
    info.update(unit_scale=scale, src_fps=b.fps, frames=len(seq.poses), start=start)
    return seq, info


# ------------------------------------------------------------------------------ the script

def load_rest_joints(path: str) -> np.ndarray:
    """(24, 3) rest joints, metres, SMPL frame, of a body asset (``body.npz``: joints,
    joint_names, smpl_to_body; :class:`cape_addon.core.body.Body`)."""
    try:
        body = Body.load(path)
    except FileNotFoundError:
        hint = " (the default body: give --body)" if path == DEFAULT_BODY else ""
        raise BvhError(f"--body {path}: no such file{hint}") from None
    except ValueError as exc:
        raise BvhError(f"--body: {exc}") from None
    if tuple(body.joint_names) != SMPL_JOINT_NAMES:
        raise BvhError(f"--body {path}: its joints are not SMPL's 24 ({', '.join(body.joint_names[:4])}, ...)")
    return body.joints @ body.smpl_to_body  # body frame -> SMPL frame (rows)


def write_pose_file(path: str, seq: PoseSequence, source: str) -> None:
    """Write ``seq`` as a pose file under a temporary name, read it back with the add-on's reader
    and only then rename it onto ``path``; on any error nothing is left at ``path``'s place."""
    why = why_not_writable(path)
    if why:
        raise BvhError(f"cannot write the pose file: {why}")
    arrays = {"poses": seq.poses, "trans": seq.trans, "mocap_framerate": np.array(seq.fps, dtype=np.float64),
              "gender": np.array("neutral"), "source": np.array(source)}
    try:
        with replaced(path, "pose file") as tmp:
            save_npz(tmp, arrays, keep_0d=True)
            back = read_pose_file(tmp)
            if back.poses.shape != seq.poses.shape or back.fps != seq.fps:
                raise BvhError(f"{path}: the written pose file reads back as {back.poses.shape} at {back.fps:g} fps")
    except OSError as exc:
        raise BvhError(f"cannot write {path}: {exc.strerror or exc}") from None


def parse(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="bvh_to_posefile.py",
        description="Convert a BVH motion-capture clip into an SMPL-style pose file (.npz: poses, trans, "
                    "mocap_framerate) for the add-on's Import Pose File and bake_anim.py --pose-file.",
        epilog="Errors: one line on stderr, exit code 1, nothing written.")
    ap.add_argument("bvh", metavar="IN.bvh", help="the BVH clip (Y up)")
    ap.add_argument("out", metavar="OUT.npz", help="the pose file to write (replaced atomically)")
    ap.add_argument("--start", type=float, default=0.0, metavar="S", help="seconds into the clip (default 0)")
    ap.add_argument("--duration", type=float, default=None, metavar="D", help="seconds to keep (default: to the end)")
    ap.add_argument("--fps", type=float, default=30.0, help="output frame rate (default 30)")
    ap.add_argument("--unit-scale", type=float, default=None, metavar="M",
                    help="metres per BVH unit for the root translation (default: the body's leg length over the BVH's)")
    ap.add_argument("--body", default=DEFAULT_BODY, metavar="BODY.npz",
                    help="body asset whose rest joints are SMPL's (default: models/cape-anny-default/body.npz)")
    ap.add_argument("--facing", default="+z", choices=sorted(FACING), help="axis the BVH's rest skeleton faces (default +z, CMU)")
    ap.add_argument("--source", default=None, metavar="TEXT",
                    help="provenance stored in the file's 'source' (default: the BVH's name and the time span)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="no progress, only the summary (and errors)")
    g.add_argument("-v", "--verbose", action="store_true", help="more detail (the BVH's joints)")
    return ap.parse_args(argv)


def run(a: argparse.Namespace) -> str:
    """Convert and write; returns the summary line."""
    if os.path.abspath(a.out) == os.path.abspath(a.bvh):
        raise BvhError(f"{a.out} is the input BVH: give another output name")
    why = why_not_writable(a.out)  # before the work (write_pose_file checks again)
    if why:
        raise BvhError(f"cannot write the pose file: {why}")
    rest_joints = load_rest_joints(a.body)
    b = read_bvh(a.bvh)
    log.info("read %s: %d joints, %d frames at %.4g fps (%.2f s)", a.bvh, len(b.names), len(b.motion), b.fps, b.duration)
    log.debug("BVH joints: %s", ", ".join(b.names))
    seq, info = convert(b, rest_joints, a.start, a.duration, a.fps, a.unit_scale, a.facing)
    log.info("joint map (SMPL <- BVH): %s", ", ".join(f"{k} <- {v}" for k, v in info["mapping"].items()))
    log.info("hinge twists: %s; %.5g m per BVH unit%s", ", ".join(f"{k} {v:+.1f} deg" for k, v in info["twists"].items())
             or "none", info["unit_scale"], "" if a.unit_scale else " (from the leg length)")
    end = a.start + (len(seq.poses) - 1) / a.fps
    source = a.source if a.source is not None else (
        f"{os.path.basename(a.bvh)}, {a.start:g} s to {end:g} s; retargeted to SMPL joints by scripts/bvh_to_posefile.py")
    if not a.out.lower().endswith(".npz"):
        log.warning("%s does not end in .npz: Import Pose File lists .npz files", a.out)
    write_pose_file(a.out, seq, source)
    return (f"{a.out}: {len(seq.poses)} frames at {a.fps:g} fps ({a.start:g} s to {end:g} s of {a.bvh}, "
            f"{len(b.motion)} frames at {b.fps:.4g} fps), {info['unit_scale']:.5g} m per BVH unit")


def main(argv=None) -> int:
    a = parse(sys.argv[1:] if argv is None else argv)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("bvh_to_posefile: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.WARNING if a.quiet else logging.DEBUG if a.verbose else logging.INFO)
    try:
        summary = run(a)
    except CapeError as exc:  # BvhError, and the core's PoseFileError / InputError
        print(f"bvh_to_posefile: error: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        log.removeHandler(handler)
    print(summary, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
