"""cape_addon.core.conditioning: the decoder inputs of a pose sequence (pose and motion window)."""
import numpy as np
import pytest

from cape_addon.core.body import CONDITION_JOINTS, SMPL_JOINT_NAMES, pose_features
from cape_addon.core.conditioning import MotionSpec, MotionSpecError, condition_sequence, motion_spec
from cape_addon.core.rotations import axis_angle_to_matrix

JOINTS = [SMPL_JOINT_NAMES[i] for i in CONDITION_JOINTS]


def manifest(window=0.4, rate=15.0, samples=6):
    spec = MotionSpec(window, rate, samples, tuple(JOINTS))
    return {"condition_joints": JOINTS, "motion": spec.to_manifest()}, spec


def still(T):
    return np.tile(np.eye(3), (T, 24, 1, 1))


def turning(T, fps, omega, joint="L_Elbow", axis=(0.0, 0.0, 1.0), start=0):
    """A joint turning at omega rad/s about an axis from frame `start` on."""
    R = still(T)
    t = np.maximum(np.arange(T) - start, 0) / fps
    R[:, SMPL_JOINT_NAMES.index(joint)] = axis_angle_to_matrix(np.outer(omega * t, axis))
    return R


def test_pose_input_is_the_condition_joints_and_pose_only_bundles_get_no_motion():
    rng = np.random.default_rng(0)
    R = axis_angle_to_matrix(rng.normal(size=(5, 24, 3)) * 0.5)
    out = condition_sequence({"condition_joints": JOINTS}, R, None, 30)
    assert set(out) == {"pose"}
    np.testing.assert_array_equal(out["pose"], pose_features(R))
    m, spec = manifest()
    out = condition_sequence(m, R, np.zeros((5, 3)), 30)
    assert out["motion"].shape == (5, spec.size) and spec.size == 6 * (14 * 3 + 3)


def test_constant_turn_gives_its_angular_step_and_the_first_frame_holds():
    m, spec = manifest()
    fps, omega = 30.0, 2.0
    R = turning(40, fps, omega)
    f = condition_sequence(m, R, None, fps)["motion"]
    ang = f[:, :spec.samples * 42].reshape(40, spec.samples, 14, 3)
    k = JOINTS.index("L_Elbow")
    # well inside the sequence every sample is omega / rate about z, the other joints still
    np.testing.assert_allclose(ang[30, :, k], np.tile([0, 0, omega / spec.rate], (spec.samples, 1)), atol=1e-6)
    assert np.abs(np.delete(ang[30], k, axis=1)).max() < 1e-9
    # before the first frame the first pose is held: frame 0 has no motion, frame 3 (0.1 s)
    # only in the samples that reach after the start
    assert np.abs(f[0]).max() == 0
    np.testing.assert_allclose(ang[3, :, k, 2], [omega / spec.rate, omega / spec.rate * 0.5, 0, 0, 0, 0], atol=1e-6)


def test_the_window_is_the_same_motion_at_any_frame_rate():
    """24 fps and 60 fps of one motion give the same window (interpolated between frames)."""
    m, spec = manifest()

    def at(fps):
        T = int(2 * fps) + 1
        t = np.arange(T) / fps
        R = still(T)
        R[:, SMPL_JOINT_NAMES.index("L_Knee")] = axis_angle_to_matrix(np.outer(1.2 * np.sin(3 * t), [1, 0, 0]))
        trans = np.stack([0.5 * t ** 2, np.zeros(T), 0.1 * np.sin(4 * t)], 1)
        return condition_sequence(m, R, trans, fps, frames=[int(1.5 * fps)])["motion"][0]

    a, b, c = at(24.0), at(60.0), at(30.0)
    assert np.abs(a).max() > 0.05
    np.testing.assert_allclose(a, c, atol=5e-3)  # linear interpolation between 24 fps frames
    np.testing.assert_allclose(b, c, atol=2e-3)


def test_root_steps_are_in_the_pelvis_frame_and_scaled():
    m, spec = manifest()
    fps, T = 30.0, 30
    R = still(T)
    R[:, 0] = axis_angle_to_matrix(np.array([0, 0, np.pi / 2]))  # pelvis turned 90° about z
    trans = np.stack([np.arange(T) / fps * 1.5, np.zeros(T), np.zeros(T)], 1)  # 1.5 m/s along x
    f = condition_sequence(m, R, trans, fps)["motion"]
    root = f[:, spec.samples * 42:].reshape(T, spec.samples, 3)
    # pelvisᵀ · (step along x) = along −y of the pelvis frame; 1.5 m/s / 15 per s / 0.1 m
    np.testing.assert_allclose(root[20], np.tile([0, -1.0, 0], (spec.samples, 1)), atol=1e-6)


def test_a_frame_depends_on_its_window_only():
    m, spec = manifest()
    fps = 30.0
    R = turning(60, fps, 1.0, start=10)
    base = condition_sequence(m, R, None, fps)["motion"]
    back = spec.frames_back(fps)  # 12 frames at 30 fps
    R2 = R.copy()
    R2[30, SMPL_JOINT_NAMES.index("L_Elbow")] = np.eye(3)
    changed = condition_sequence(m, R2, None, fps)["motion"]
    diff = np.abs(changed - base).max(1) > 1e-9
    # at 30 fps the 15 Hz window reads every other frame: frame 30 is in the windows of the
    # frames 30, 32, ..., 30 + back
    reads = np.zeros(60, bool)
    reads[30:30 + back + 1:2] = True
    np.testing.assert_array_equal(diff, reads)
    # a subset of frames gives the same rows as the whole sequence
    np.testing.assert_array_equal(condition_sequence(m, R, None, fps, frames=[5, 40])["motion"], base[[5, 40]])


@pytest.mark.parametrize("bad, msg", [
    ({"window_s": 0.5, "rate": 15, "samples": 3, "joints": JOINTS}, "must equal window_s"),
    ({"window_s": 0.5, "rate": 15, "samples": 10 ** 9, "joints": JOINTS}, "samples"),
    ({"window_s": 0.5, "rate": 16, "samples": 7, "joints": ["Tail"]}, "must equal"),
    ({"window_s": 0.5, "rate": 14, "samples": 7}, "needs window_s"),
    ({"window_s": 0.4, "rate": 15, "samples": 6, "joints": ["Tail"]}, "SMPL joints"),
    ({"window_s": 0.4, "rate": 15, "samples": 6, "joints": JOINTS, "size": 5}, "layout gives"),
    ("window", "must be an object"),
])
def test_malformed_motion_declarations_are_refused(bad, msg):
    with pytest.raises(MotionSpecError, match=msg):
        motion_spec({"condition_joints": JOINTS, "motion": bad})


def test_bad_sequences_are_refused():
    m, _ = manifest()
    with pytest.raises(ValueError, match=r"\(T, 24, 3, 3\)"):
        condition_sequence(m, np.zeros((3, 14, 3, 3)), None, 30)
    R = still(4)
    R[2, 3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        condition_sequence(m, R, None, 30)
    with pytest.raises(ValueError, match="fps"):
        condition_sequence(m, still(4), None, 0)
    with pytest.raises(ValueError, match=r"translation must be \(4, 3\)"):
        condition_sequence(m, still(4), np.zeros((3, 3)), 30)
