"""Pose files: reading them (cape_addon.core.posefile.read_pose_file: every defect named with the file and
the key) and playing them at another frame rate (resample): rotations by slerp,
translation linearly, the same duration, the first and last frames exact."""
import numpy as np
import pytest

from cape_addon.core.posefile import PoseSequence, resample
from cape_addon.core.rotations import axis_angle_to_matrix


def _seq(F, fps, seed=0):
    rng = np.random.default_rng(seed)
    aa = rng.normal(size=(F, 24, 3))
    aa *= (rng.uniform(0.1, 2.5, (F, 24)) / np.linalg.norm(aa, axis=-1))[..., None]
    return PoseSequence(aa.reshape(F, 72), rng.normal(size=(F, 3)), float(fps), "test")


def _angle(a, b):
    """Per joint, the distance between two rotations (Frobenius norm of the difference of their
    matrices: 2√2 sin(θ/2) for an angle θ between them; exact near 0, unlike arccos)."""
    Ra, Rb = axis_angle_to_matrix(a.reshape(-1, 24, 3)), axis_angle_to_matrix(b.reshape(-1, 24, 3))
    return np.linalg.norm(Ra - Rb, axis=(-2, -1))


def test_midpoint_is_the_slerp_halfway_rotation():
    """2 frames at 1 fps into 2 fps: the middle frame is the rotation halfway along the shortest
    arc between them (hand-computed: R0 · exp(½ log(R0ᵀ R1))), the translation the average."""
    src = _seq(2, 1.0)
    out = resample(src, 2.0)
    assert len(out.poses) == 3 and out.fps == 2.0
    R0, R1 = axis_angle_to_matrix(src.poses.reshape(2, 24, 3))
    from cape_addon.core.rotations import matrix_to_axis_angle

    rel = matrix_to_axis_angle(np.swapaxes(R0, -1, -2) @ R1)
    half = R0 @ axis_angle_to_matrix(0.5 * rel)
    np.testing.assert_allclose(axis_angle_to_matrix(out.poses[1].reshape(24, 3)), half, atol=1e-9)
    np.testing.assert_allclose(out.trans[1], src.trans.mean(0), atol=1e-12)
    # halfway in angle: equal arcs to both ends
    np.testing.assert_allclose(_angle(out.poses[1], src.poses[0]), _angle(out.poses[1], src.poses[1]), atol=1e-9)


def test_in_between_frames_turn_at_constant_speed():
    """2 frames at 1 fps into 5 fps: the frame at fraction t (1/5 ... 4/5) is R0 · exp(t log(R0ᵀ R1)),
    the rotation a fraction t along the arc (a normalised linear blend agrees only at ½)."""
    from cape_addon.core.rotations import matrix_to_axis_angle

    src = _seq(2, 1.0, seed=3)
    out = resample(src, 5.0)
    assert len(out.poses) == 6
    R0, R1 = axis_angle_to_matrix(src.poses.reshape(2, 24, 3))
    rel = matrix_to_axis_angle(np.swapaxes(R0, -1, -2) @ R1)
    for k in range(1, 5):
        t = k / 5
        np.testing.assert_allclose(axis_angle_to_matrix(out.poses[k].reshape(24, 3)), R0 @ axis_angle_to_matrix(t * rel),
                                   atol=1e-9, err_msg=f"t = {t}")
        np.testing.assert_allclose(out.trans[k], (1 - t) * src.trans[0] + t * src.trans[1], atol=1e-12)


@pytest.mark.parametrize("src_fps", [60, 120])
@pytest.mark.parametrize("dst_fps", [24, 25, 30])
def test_rates_keep_duration_and_the_end_frames(src_fps, dst_fps):
    F = src_fps * 2 + 1  # exactly 2 s
    src = _seq(F, src_fps, seed=src_fps + dst_fps)
    out = resample(src, dst_fps)
    assert len(out.poses) == 2 * dst_fps + 1 and out.fps == dst_fps
    assert _angle(out.poses[0], src.poses[0]).max() < 1e-9 and _angle(out.poses[-1], src.poses[-1]).max() < 1e-9
    np.testing.assert_allclose(out.trans[[0, -1]], src.trans[[0, -1]], atol=1e-12)
    # every output frame that falls on a source frame is that source frame
    for k in range(0, len(out.poses), dst_fps):
        j = round(k * src_fps / dst_fps)
        if abs(k * src_fps / dst_fps - j) < 1e-9:
            assert _angle(out.poses[k], src.poses[j]).max() < 1e-8


def test_same_rate_is_a_copy():
    src = _seq(5, 30)
    out = resample(src, 30)
    np.testing.assert_array_equal(out.poses, src.poses)
    assert out.poses is not src.poses


def test_a_window_starts_at_start_and_keeps_duration():
    """resample(seq, fps, start, duration): the part from ``start`` s, ``duration`` s long, its
    first frame at ``start`` (between two source frames here), the same rotations and
    translations as the whole sequence resampled at those times; cut at the sequence's end; a
    start outside the sequence refused."""
    from cape_addon.core.errors import InputError

    src = _seq(11, 10.0, seed=5)  # 1 s at 10 fps
    whole = resample(src, 40.0)  # every 25 ms
    part = resample(src, 40.0, start=0.125, duration=0.5)
    assert len(part.poses) == 21 and part.fps == 40.0
    assert _angle(part.poses, whole.poses[5:26]).max() < 1e-9
    np.testing.assert_allclose(part.trans, whole.trans[5:26], atol=1e-12)
    # same rate, a window: not the whole copy
    same = resample(src, 10.0, start=0.3)
    assert len(same.poses) == 8 and _angle(same.poses, src.poses[3:]).max() < 1e-9
    assert len(resample(src, 40.0, start=0.75, duration=5.0).poses) == 11  # to the end
    for start in (-0.1, 1.01):
        with pytest.raises(InputError, match=r"start .* s is outside the sequence \(0 to 1 s\)"):
            resample(src, 40.0, start=start)
    with pytest.raises(InputError, match="duration -1 s must be 0 or more"):
        resample(src, 40.0, duration=-1.0)


def _npz(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def _huge_npz(path):
    """An .npz whose 'poses' header declares 10^12 × 156 float64 values (1.1 PiB) with no data."""
    import io
    import zipfile

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 156)})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("poses.npy", buf.getvalue())
    return str(path)


@pytest.mark.parametrize("make,fragment", [
    (lambda p: _npz(p, poses=np.array(["1 2 3 4"])), "'poses' must hold numbers ((frames, ≥72) axis-angle values), got <U7"),
    (lambda p: _npz(p, poses=np.zeros((4, 72)), trans=np.array(["a", "b", "c"])), "'trans' must hold numbers ((4, 3) metres)"),
    (lambda p: _npz(p, poses=np.zeros((4, 72)), mocap_framerate=np.array("fast")), "'mocap_framerate' must be a frame rate"),
    (_huge_npz, "'poses' declares (1000000000000, 156) float64 values (1,162,291 GiB), beyond the 1 GiB"),
    (lambda p: _npz(p, poses=np.where(np.arange(156) == 100, np.nan, 0.0)[None].repeat(3, 0)),
     "'poses' contains NaN or infinity (first at frame 0, value 100)"),  # a SMPL-H hand column, unused but refused
])
def test_a_bad_pose_file_names_the_file_the_key_and_what_was_expected(tmp_path, make, fragment):
    from cape_addon.core.posefile import PoseFileError, read_pose_file

    path = make(tmp_path / "walk.npz")
    with pytest.raises(PoseFileError) as err:
        read_pose_file(path)
    assert str(err.value).startswith("walk.npz: ") and fragment in str(err.value), str(err.value)
