"""Rotation helpers (numpy only, no bpy).

Conventions: rotation matrices act on column vectors (``v' = R @ v``); axis-angle vectors have
the rotation angle in radians as their norm, as in SMPL's 72 pose parameters.
"""
from __future__ import annotations

import numpy as np


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula.

    Args:
        axis_angle: (..., 3) radians.
    Returns:
        (..., 3, 3) rotation matrices (float64).
    """
    aa = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)  # (..., 1)
    small = angle < 1e-12
    axis = aa / np.where(small, 1.0, angle)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zeros = np.zeros_like(x)
    K = np.stack([zeros, -z, y, z, zeros, -x, -y, x, zeros], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    s = np.sin(angle)[..., None]
    c = np.cos(angle)[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    R = eye + s * K + (1.0 - c) * (K @ K)
    return np.where(small[..., None], eye, R)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`axis_angle_to_matrix`, robust near 0 and pi.

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (..., 3) axis-angle vectors, angle in [0, pi].
    """
    R = np.asarray(R, dtype=np.float64)
    q = matrix_to_quaternion(R)
    w = q[..., 0]
    xyz = q[..., 1:]
    sin_half = np.linalg.norm(xyz, axis=-1)
    # canonical hemisphere: w >= 0 so that the angle is in [0, pi]
    sign = np.where(w < 0, -1.0, 1.0)
    w = w * sign
    xyz = xyz * sign[..., None]
    angle = 2.0 * np.arctan2(sin_half, w)
    scale = np.where(sin_half < 1e-12, 2.0, angle / np.maximum(sin_half, 1e-300))
    return xyz * scale[..., None]


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) unit quaternions (w, x, y, z)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    cands = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )  # (..., 4, 4): row k is 4*q*q_k up to scale
    diag = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction ``a`` to direction ``b``.

    Args:
        a, b: (3,) vectors (need not be unit).
    Returns:
        (3, 3) rotation matrix R with R @ a/|a| == b/|b|.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # 180 degrees: any axis perpendicular to a
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return axis_angle_to_matrix(perp / np.linalg.norm(perp) * np.pi)
    return axis_angle_to_matrix(axis / s * np.arctan2(s, c))


def change_of_frame(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Express rotations given in frame A in frame B, where ``C`` maps A-vectors to B-vectors.

    Args:
        R: (..., 3, 3) rotations in frame A.
        C: (3, 3) orthonormal change of basis, v_B = C @ v_A.
    Returns:
        (..., 3, 3) the same rotations in frame B: C @ R @ C^T.
    """
    C = np.asarray(C, dtype=np.float64)
    return C @ np.asarray(R, dtype=np.float64) @ C.T
