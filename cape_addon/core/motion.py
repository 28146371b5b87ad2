"""A built-in demo motion in SMPL's pose convention (numpy only): walk, arm raises, a twist and
a squat, as 72-d axis-angle poses (SMPL frame: Y up, the body faces +Z)."""
from __future__ import annotations

import numpy as np

from .body import SMPL_JOINT_NAMES
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle

J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}


def _rx(a):
    return axis_angle_to_matrix(np.stack([a, 0 * a, 0 * a], -1))


def _ry(a):
    return axis_angle_to_matrix(np.stack([0 * a, a, 0 * a], -1))


def _rz(a):
    return axis_angle_to_matrix(np.stack([0 * a, 0 * a, a], -1))


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def demo_motion(n_frames: int = 120, fps: float = 24.0) -> tuple[np.ndarray, np.ndarray]:
    """A few seconds of motion touching every conditioning joint.

    Returns:
        poses (n_frames, 72) radians (SMPL axis-angle) and root translations (n_frames, 3)
        metres (SMPL frame), both smooth and periodic-free.
    """
    t = np.arange(n_frames) / fps
    T = n_frames / fps
    R = np.tile(np.eye(3), (n_frames, 24, 1, 1))
    # segment weights over the clip: walk (first 45 %), arms & twist (45-75 %), squat (75-100 %)
    u = t / T
    w_walk = 1 - _smooth((u - 0.40) / 0.08)
    w_arms = _smooth((u - 0.40) / 0.08) * (1 - _smooth((u - 0.70) / 0.08))
    w_squat = _smooth((u - 0.70) / 0.08)
    ph = 2 * np.pi * t / 1.1  # a 1.1 s gait cycle
    # legs
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        hip = w_walk * (-0.45 * np.sin(ph * 1.0 + (0 if side == "L" else np.pi))) + w_squat * -1.3 * np.sin(np.pi * _smooth((u - 0.72) / 0.26))
        knee = w_walk * 0.6 * np.clip(np.sin(ph + (0 if side == "L" else np.pi) + 1.2), 0, None) \
            + w_squat * 2.0 * np.sin(np.pi * _smooth((u - 0.72) / 0.26))
        ankle = w_squat * -0.5 * np.sin(np.pi * _smooth((u - 0.72) / 0.26))
        R[:, J[f"{side}_Hip"]] = _rx(hip) @ _rz(sgn * 0.05 * np.ones_like(t))
        R[:, J[f"{side}_Knee"]] = _rx(knee)
        R[:, J[f"{side}_Ankle"]] = _rx(ankle)
    # arms: lowered for the walk and swinging; raised front / side / overhead afterwards
    raise_ = np.clip((u - 0.45) / 0.25, 0, 1)
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        swing = 0.5 * np.sin(ph + (np.pi if side == "L" else 0.0))
        lower = -sgn * 1.25 * w_walk + -sgn * 1.25 * w_squat * 0.2
        up = w_arms * sgn * (0.2 + 1.3 * np.sin(np.pi * raise_ * (1.0 if side == "L" else 1.5)))
        fwd = w_squat * -1.3
        R[:, J[f"{side}_Shoulder"]] = _rx(w_walk * swing) @ _ry(sgn * fwd) @ _rz(lower + up)
        R[:, J[f"{side}_Elbow"]] = _ry(-sgn * (0.35 * w_walk + 0.9 * w_arms * np.sin(np.pi * raise_) ** 2))
        R[:, J[f"{side}_Collar"]] = _rz(sgn * 0.15 * w_arms * np.sin(np.pi * raise_))
    # torso: counter-rotation in the walk, twist and side bend with the arms, lean in the squat
    twist = w_walk * 0.12 * np.sin(ph) + w_arms * 0.45 * np.sin(2 * np.pi * raise_)
    bend = w_arms * 0.25 * np.sin(np.pi * raise_) + w_squat * 0.35 * np.sin(np.pi * _smooth((u - 0.72) / 0.26))
    for j, k in (("Spine1", 0.4), ("Spine2", 0.3), ("Spine3", 0.3)):
        R[:, J[j]] = _ry(k * twist) @ _rx(k * bend) @ _rz(k * 0.3 * w_arms * np.sin(2 * np.pi * raise_))
    R[:, J["Neck"]] = _ry(-0.5 * twist) @ _rx(-0.3 * bend)
    poses = matrix_to_axis_angle(R).reshape(n_frames, 72)
    transl = np.zeros((n_frames, 3))
    transl[:, 1] = -0.03 * w_walk * np.abs(np.sin(ph)) - 0.35 * w_squat * np.sin(np.pi * _smooth((u - 0.72) / 0.26))
    transl[:, 2] = 0.0
    return poses, transl
