"""Pose features from an armature's bone matrices, independent of object transforms, bone roll
and scale (numpy only).

Terms. For a bone b, ``rest_b`` is its rest matrix and ``posed_b`` its posed matrix, both in
armature space (Blender: ``bone.matrix_local`` and ``pose_bone.matrix``). Its *delta*
``Δ_b = rot(posed_b) · rot(rest_b)^T`` is the rotation the bone underwent, in armature axes; it
does not depend on the bone's roll or rest orientation. SMPL's local rotation of joint j with
parent p is ``R_j = Δ_p^T · Δ_j`` (every SMPL joint's rest orientation is the identity, so its
pose parameters are exactly these deltas taken relative to the parent).
"""
from __future__ import annotations

import numpy as np

from .body import SMPL_JOINT_NAMES, SMPL_PARENTS


def orthonormalize(M: np.ndarray) -> np.ndarray:
    """Closest rotation (polar decomposition) of (..., 3, 3) matrices; strips scale and shear."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64)[..., :3, :3])
    R = U @ Vt
    # keep proper rotations (det +1); a mirrored matrix flips its last axis
    d = np.linalg.det(R)
    U[..., :, 2] *= np.where(d < 0, -1.0, 1.0)[..., None]
    return U @ Vt


def bone_deltas(rest: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Δ = rot(posed) rot(rest)^T for (..., 3|4, 3|4) matrices → (..., 3, 3)."""
    Rr = orthonormalize(rest)
    Rp = orthonormalize(posed)
    return Rp @ np.swapaxes(Rr, -1, -2)


def smpl_local_rotations(deltas: dict[str, np.ndarray], joints: list[str], frame: np.ndarray,
                         rest_offsets: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Local rotations of SMPL joints, in the bundle frame.

    Args:
        deltas: SMPL joint name → (B, 3, 3) bone delta in armature axes; must hold every joint of
            ``joints`` and each one's SMPL parent (``Pelvis`` for the hips and ``Spine1``), except
            that a missing ``Pelvis`` counts as unrotated.
        joints: the joints wanted, e.g. the bundle's ``condition_joints``.
        frame: (3, 3) rotation taking armature-axis vectors to bundle-frame vectors.
        rest_offsets: optional joint → (3, 3) rotation (bundle frame) taking the bundle body's
            T-pose bone to the armature's rest bone, for rigs whose rest is not a T-pose (an
            A-pose MakeHuman rig): each bone's rotation from the T-pose is ``Δ_j O_j``.
    Returns:
        (B, len(joints), 3, 3) local rotations ``(Δ_p O_p)^T (Δ_j O_j)`` with Δ in the bundle
        frame (``F Δ_p^T Δ_j F^T`` without offsets).
    """
    F = np.asarray(frame, dtype=np.float64)
    O = rest_offsets or {}

    def global_(name):
        D = F @ deltas[name] @ F.T
        return D @ O[name] if name in O else D

    out = []
    for name in joints:
        p = SMPL_PARENTS[SMPL_JOINT_NAMES.index(name)]
        parent = SMPL_JOINT_NAMES[p] if p >= 0 else None
        Gj = global_(name)
        if parent is None or (parent == "Pelvis" and parent not in deltas):
            Gp = np.broadcast_to(O.get(parent, np.eye(3)), Gj.shape)
        else:
            Gp = global_(parent)
        out.append(np.swapaxes(Gp, -1, -2) @ Gj)
    return np.stack(out, axis=1)


def rest_offsets(bundle_joints: dict[str, np.ndarray], rig_joints: dict[str, np.ndarray], chain: dict[str, str],
                 tol_deg: float = 2.0) -> dict[str, np.ndarray]:
    """Per joint, the smallest rotation taking the bundle body's rest bone (joint → chain child)
    to the rig's rest bone, both in the bundle frame; joints within ``tol_deg`` are left out
    (a rig in the bundle's T-pose gets no offsets at all), and so are joints whose bone has no
    direction, its two ends at one point (there is nothing to align: it was a rotation of NaN)."""
    from .rotations import rotation_between

    out = {}
    for j, c in chain.items():
        if j in bundle_joints and c in bundle_joints and j in rig_joints and c in rig_joints:
            a = bundle_joints[c] - bundle_joints[j]
            b = rig_joints[c] - rig_joints[j]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if min(na, nb) < 1e-9:
                continue
            cosang = np.dot(a, b) / max(na * nb, 1e-12)
            if np.degrees(np.arccos(np.clip(cosang, -1, 1))) > tol_deg:
                out[j] = rotation_between(a, b)
    return out


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama), R a proper rotation.

    Args:
        src, dst: (V, 3) corresponding points.
    Returns:
        s (float), R (3, 3), t (3,).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s
