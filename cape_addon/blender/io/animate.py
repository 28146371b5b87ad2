"""Keyframing SMPL-style pose sequences onto an armature (any bone hierarchy, any rest pose)."""
from __future__ import annotations

import numpy as np

from ...core.body import SMPL_JOINT_NAMES, SMPL_PARENTS
from ...core.fit import CHAIN_CHILD
from ...core.pose import orthonormalize, rest_offsets, similarity_fit
from ...core.rotations import axis_angle_to_matrix, change_of_frame, matrix_to_quaternion
from . import compat


def rig_frame(arm, bone_map: dict[str, str], body_joints: dict[str, np.ndarray]):
    """How an armature sits against a body: (scale s, rotation R) with body ≈ s R armature + t,
    from the rest heads of the mapped bones (armature space) and the body's joints."""
    names = [j for j in bone_map if j in body_joints and bone_map[j] in arm.data.bones]
    src = np.stack([np.array(arm.data.bones[bone_map[j]].head_local) for j in names])
    dst = np.stack([body_joints[j] for j in names])
    s, R, _ = similarity_fit(src, dst)
    return s, R


def keyframe_smpl_motion(arm, poses: np.ndarray, transl: np.ndarray | None, bone_map: dict[str, str],
                         body_joints: dict[str, np.ndarray], smpl_to_body: np.ndarray, frame_start: int = 1,
                         relative_translation: bool = False) -> int:
    """Key the mapped bones (rotations; the Pelvis bone's location) for each frame of an SMPL
    pose sequence, so that the rig takes the poses SMPL would.

    The armature may have other bones between the mapped ones (they stay at rest) and another
    rest pose than the body's T-pose: each mapped bone's rest is compared with the body's bone
    (smallest rotation between them) and the pose is applied relative to the T-pose.

    Args:
        poses: (F, 72) SMPL axis-angle, radians (SMPL frame).
        transl: optional (F, 3) root translation, metres, SMPL frame.
        bone_map: SMPL joint → bone name.
        body_joints: the reference body's rest joints (body frame, metres), e.g. the bundle's.
        smpl_to_body: (3, 3) SMPL frame → body frame.
        relative_translation: apply ``transl - transl[0]`` (the motion starts where the rig stands).
    Returns:
        the last keyed frame.
    """
    poses = np.asarray(poses, dtype=np.float64)
    F = len(poses)
    s, R = rig_frame(arm, bone_map, body_joints)  # body ≈ s R arm
    C = R.T @ np.asarray(smpl_to_body)  # SMPL frame → armature axes
    rest = {pb.name: orthonormalize(np.array(arm.data.bones[pb.name].matrix_local)) for pb in arm.pose.bones}
    Q, basis = _bone_rotations(arm, _smpl_world_rotations(poses, C), bone_map, _rest_offsets(arm, bone_map, body_joints, s, R), rest)
    fcurves, _, _ = compat.key_fcurves(arm, create=True, id_type="OBJECT")
    frames = np.arange(frame_start, frame_start + F)
    _key_rotations(arm, fcurves, basis, frames)
    pelvis = bone_map.get("Pelvis")
    if transl is not None and pelvis in arm.pose.bones:
        t = np.asarray(transl, dtype=np.float64)
        if relative_translation:
            t = t - t[:1]
        _key_root(arm, fcurves, pelvis, (t @ C.T) / s, Q, rest, frames)  # armature axes and units
    return frame_start + F - 1


def _smpl_world_rotations(poses: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(F, 24, 3, 3) each SMPL joint's rotation from the T-pose, accumulated down the SMPL
    hierarchy, in armature axes (``C``: SMPL frame → armature axes)."""
    F = len(poses)
    L = change_of_frame(axis_angle_to_matrix(poses.reshape(F, 24, 3)), C)  # (F, 24, 3, 3) armature axes
    G = np.empty_like(L)
    for j in range(24):
        p = SMPL_PARENTS[j]
        G[:, j] = L[:, j] if p < 0 else G[:, p] @ L[:, j]
    return G


def _rest_offsets(arm, bone_map: dict[str, str], body_joints: dict[str, np.ndarray], s: float, R: np.ndarray) -> dict:
    """Joint → (3, 3) the rotation from the body's T-pose bone to the rig's rest bone, in
    armature axes (the rig's rest pose need not be a T-pose)."""
    rig = {j: R @ np.array(arm.data.bones[b].head_local) * s for j, b in bone_map.items() if b in arm.data.bones}
    for j, b in bone_map.items():  # a chain child that is not mapped: the bone's own tail
        c = CHAIN_CHILD.get(j)
        if c and c not in rig and b in arm.data.bones:
            rig[c] = R @ np.array(arm.data.bones[b].tail_local) * s
    return {j: R.T @ O @ R for j, O in rest_offsets(body_joints, rig, CHAIN_CHILD).items()}


def _bone_rotations(arm, G: np.ndarray, bone_map: dict[str, str], offs: dict, rest: dict) -> tuple[dict, dict]:
    """Per pose bone, root first: its posed rotation Q (F, 3, 3) in armature space and, for the
    mapped bones, the basis rotation (F, 3, 3) to key. Unmapped bones keep their rest relative
    to their parent."""
    F = len(G)
    by_bone = {b: j for j, b in bone_map.items()}
    Q: dict[str, np.ndarray] = {}
    basis: dict[str, np.ndarray] = {}
    for pb in arm.pose.bones:  # parents come before children
        name, parent = pb.name, (pb.parent.name if pb.parent else None)
        Rb = rest[name]
        j = by_bone.get(name)
        if j is None:
            Q[name] = np.broadcast_to(Rb, (F, 3, 3)) if parent is None else Q[parent] @ rest[parent].T @ Rb
            continue
        D = G[:, SMPL_JOINT_NAMES.index(j)]
        if j in offs:
            D = D @ offs[j].T  # the bone's rotation from its own rest: G O^-1
        Q[name] = D @ Rb
        # posed = posed_parent · rest_parent⁻¹ · rest · basis  (rotation parts)
        ref = Rb if parent is None else Q[parent] @ rest[parent].T @ Rb
        basis[name] = np.swapaxes(ref, -1, -2) @ Q[name]
    return Q, basis


def _key_rotations(arm, fcurves, basis: dict, frames: np.ndarray) -> None:
    """Quaternion keys of the bases (F, 3, 3) on their bones, sign-continuous, all frames of a
    channel at once (keyframe_insert per frame is slow)."""
    for name, B in basis.items():
        pb = arm.pose.bones[name]
        q = matrix_to_quaternion(B)
        for k in range(1, len(q)):  # no flips between keys
            if np.dot(q[k - 1], q[k]) < 0:
                q[k] = -q[k]
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = q[0].tolist()
        path = f'pose.bones["{name}"].rotation_quaternion'
        for c in range(4):
            compat.set_keys(compat.new_fcurve(fcurves, path, c, name), frames, q[:, c])


def _key_root(arm, fcurves, pelvis: str, t_arm: np.ndarray, Q: dict, rest: dict, frames: np.ndarray) -> None:
    """Location keys of the root bone for the translation ``t_arm`` (F, 3), armature axes and
    units: in the bone's rest frame, under its parent's pose."""
    pb = arm.pose.bones[pelvis]
    Rp = rest[pelvis]
    if pb.parent is not None:
        par = pb.parent.name
        loc = np.einsum("fij,fj->fi", np.swapaxes(Q[par] @ rest[par].T @ Rp, -1, -2), t_arm)
    else:
        loc = t_arm @ Rp
    pb.location = loc[0].tolist()
    for c in range(3):
        compat.set_keys(compat.new_fcurve(fcurves, f'pose.bones["{pelvis}"].location', c, pelvis), frames, loc[:, c])


def apply_motion(arm, bundle, poses, transl, bone_map: dict[str, str], frame_start: int = 1,
                 relative_translation: bool = False) -> int:
    """:func:`keyframe_smpl_motion` against the bundle's body (its joints and SMPL frame)."""
    body = bundle.body
    joints = {n: body.joints[i] for i, n in enumerate(body.joint_names)}
    return keyframe_smpl_motion(arm, poses, transl, bone_map, joints, body.smpl_to_body, frame_start, relative_translation)


def key_demo_motion(obj, arm, bundle, n_frames: int, fps: float = 24.0, frame_start: int = 1) -> np.ndarray:
    """Key the built-in demo motion (:func:`core.motion.demo_motion`: a walk, an arm raise and a
    squat) on ``arm``, through ``obj``'s bone map; returns the poses (n_frames, 72)."""
    from ...core.motion import demo_motion

    poses, transl = demo_motion(n_frames, fps=fps)
    bone_map = {it.joint: it.bone for it in obj.cape.bone_map if it.bone}
    apply_motion(arm, bundle, poses, transl, bone_map, frame_start=frame_start)
    return poses
