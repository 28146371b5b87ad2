"""Keyframing SMPL-style pose sequences onto an armature whose hierarchy follows SMPL's."""
from __future__ import annotations

import numpy as np
from mathutils import Matrix

from ..core.body import SMPL_JOINT_NAMES
from ..core.pose import basis_rotation_for_local, orthonormalize
from ..core.rotations import axis_angle_to_matrix, change_of_frame, matrix_to_quaternion


def keyframe_smpl_motion(arm, poses: np.ndarray, transl: np.ndarray | None, smpl_to_arm: np.ndarray,
                         bone_map: dict[str, str], frame_start: int = 1, scale: float = 1.0) -> int:
    """Key every mapped bone's rotation (and the pelvis location) for each frame.

    Args:
        arm: armature object whose bone hierarchy matches SMPL's for the mapped joints.
        poses: (F, 72) SMPL axis-angle, radians.
        transl: optional (F, 3) root translation, metres, SMPL frame.
        smpl_to_arm: (3, 3) rotation taking SMPL-frame vectors to armature space axes.
        bone_map: SMPL joint → bone name (joints not in it are skipped).
        scale: armature units per metre (for the translation).
    Returns:
        the last keyed frame.
    """
    poses = np.asarray(poses, dtype=np.float64)
    F = len(poses)
    R = change_of_frame(axis_angle_to_matrix(poses.reshape(F, 24, 3)), smpl_to_arm)  # (F, 24, 3, 3)
    pelvis = bone_map.get("Pelvis")
    for j, name in enumerate(SMPL_JOINT_NAMES):
        bname = bone_map.get(name)
        if not bname or bname not in arm.pose.bones:
            continue
        pb = arm.pose.bones[bname]
        rest = np.array(arm.data.bones[bname].matrix_local)[:3, :3]
        q = matrix_to_quaternion(basis_rotation_for_local(R[:, j], rest))  # (F, 4) w, x, y, z
        pb.rotation_mode = "QUATERNION"
        prev = None
        for k in range(F):
            qk = q[k] if prev is None or np.dot(prev, q[k]) >= 0 else -q[k]  # no flips between keys
            prev = qk
            pb.rotation_quaternion = qk.tolist()
            pb.keyframe_insert("rotation_quaternion", frame=frame_start + k, group=bname)
    if transl is not None and pelvis in arm.pose.bones:
        pb = arm.pose.bones[pelvis]
        rest = orthonormalize(np.array(arm.data.bones[pelvis].matrix_local))
        t = (np.asarray(transl, dtype=np.float64) @ np.asarray(smpl_to_arm).T) * scale  # armature axes
        loc = t @ rest  # the bone's own axes (rest^T t)
        for k in range(F):
            pb.location = loc[k].tolist()
            pb.keyframe_insert("location", frame=frame_start + k, group=pelvis)
    return frame_start + F - 1


def rest_pose(arm) -> None:
    for pb in arm.pose.bones:
        pb.matrix_basis = Matrix.Identity(4)
