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


def smpl_local_rotations(deltas: dict[str, np.ndarray], joints: list[str], frame: np.ndarray) -> np.ndarray:
    """Local rotations of SMPL joints, in the bundle frame.

    Args:
        deltas: SMPL joint name → (B, 3, 3) bone delta in armature axes; must hold every joint of
            ``joints`` and each one's SMPL parent (``Pelvis`` for the hips and ``Spine1``), except
            that a missing ``Pelvis`` counts as unrotated.
        joints: the joints wanted, e.g. the bundle's ``condition_joints``.
        frame: (3, 3) rotation taking armature-axis vectors to bundle-frame vectors.
    Returns:
        (B, len(joints), 3, 3) local rotations ``F Δ_p^T Δ_j F^T``.
    """
    F = np.asarray(frame, dtype=np.float64)
    any_delta = next(iter(deltas.values()))
    eye = np.broadcast_to(np.eye(3), any_delta.shape)
    out = []
    for name in joints:
        p = SMPL_PARENTS[SMPL_JOINT_NAMES.index(name)]
        parent = SMPL_JOINT_NAMES[p] if p >= 0 else None
        Dj = deltas[name]
        Dp = deltas.get(parent, eye) if parent == "Pelvis" or parent is None else deltas[parent]
        out.append(F @ (np.swapaxes(Dp, -1, -2) @ Dj) @ F.T)
    return np.stack(out, axis=1)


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


def basis_rotation_for_local(local_world_axes: np.ndarray, rest_rot: np.ndarray) -> np.ndarray:
    """Blender pose-bone basis rotation that realises an SMPL-style local rotation.

    For a bone whose armature parent is its SMPL parent, ``posed = parent_posed ·
    parent_rest^-1 · rest · basis`` gives ``R_local = rot(rest) · basis · rot(rest)^T``.

    Args:
        local_world_axes: (..., 3, 3) local rotation about armature axes.
        rest_rot: (3, 3) or (..., 3, 3) the bone's rest matrix (rotation part used).
    Returns:
        (..., 3, 3) basis rotation in the bone's own rest frame.
    """
    Rr = orthonormalize(rest_rot)
    return np.swapaxes(Rr, -1, -2) @ local_world_axes @ Rr
