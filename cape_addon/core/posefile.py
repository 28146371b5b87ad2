"""SMPL-style pose sequence files (``.npz`` as AMASS stores them), read, checked and resampled
(numpy only).

Keys: ``poses`` (F, ≥72): axis-angle per joint, SMPL order, SMPL frame (the first 72 values
are SMPL's 24 joints; SMPL-H/SMPL-X files carry hand and face joints after the 22 body
joints, whose values 66–71 then stand for the hands); optional ``trans`` (F, 3) root
translation, metres; optional ``mocap_framerate`` (or ``mocap_frame_rate``, ``fps``), frames/s.
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass

import numpy as np

from .rotations import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_quaternion
from .errors import CapeError, InputError
from .npzio import npy_header


class PoseFileError(CapeError):
    """The pose file is unusable; the message says why."""


@dataclass
class PoseSequence:
    poses: np.ndarray  # (F, 72) radians
    trans: np.ndarray | None  # (F, 3) metres or None
    fps: float
    source: str = ""


FPS_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps", "framerate")


#: the most a pose file's arrays may declare, in bytes: 5,000 frames of SMPL-X at 120 fps are
#: a few MB; a header that declares more is a damaged or hostile file, refused before reading
MAX_ARRAY_BYTES = 1 << 30


def _npz_headers(path: str) -> dict[str, tuple[tuple, np.dtype]]:
    """{key: (shape, dtype)} of an .npz's arrays, from the .npy headers alone (nothing read)."""
    out = {}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with z.open(info) as fh:
                shape, _, dtype = npy_header(fh)
            out[info.filename[:-4]] = (tuple(shape), dtype)
    return out


def _numbers(data: dict, key: str, name: str, what: str) -> np.ndarray:
    a = data[key]
    if a.dtype.kind not in "biuf":
        raise PoseFileError(f"{name}: '{key}' must hold numbers ({what}), got {a.dtype} values")
    return np.asarray(a, dtype=np.float64)


def read_pose_file(path: str, default_fps: float = 30.0) -> PoseSequence:
    """Load and check a pose file; raises :class:`PoseFileError` naming the file, the key and
    what was expected. Only ``poses``, ``trans`` and the frame-rate key are read, and only
    after their headers declare sane sizes (:data:`MAX_ARRAY_BYTES`)."""
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise PoseFileError(f"{path}: no such file")
    wanted = ("poses", "trans") + FPS_KEYS
    try:
        headers = _npz_headers(path)
        for k in wanted:
            if k in headers:
                shape, dtype = headers[k]
                size = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
                if size > MAX_ARRAY_BYTES:
                    raise PoseFileError(f"{name}: '{k}' declares {shape} {dtype} values ({size / 2**30:,.0f} GiB), "
                                        f"beyond the {MAX_ARRAY_BYTES >> 30} GiB a pose file may hold")
        with np.load(path, allow_pickle=False) as d:
            data = {k: d[k] for k in wanted if k in d.files}
    except PoseFileError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise PoseFileError(f"{name}: not a readable .npz pose file ({exc.__class__.__name__}: {exc})") from exc
    if "poses" not in data:
        raise PoseFileError(f"{name}: no 'poses' array (found {sorted(headers) or 'nothing'})")
    poses = _numbers(data, "poses", name, "(frames, ≥72) axis-angle values")
    if poses.ndim != 2 or poses.shape[1] < 72:
        raise PoseFileError(f"{name}: 'poses' must be (frames, ≥72) axis-angle values, got {poses.shape}")
    if len(poses) == 0:
        raise PoseFileError(f"{name}: 'poses' has no frames")
    if not np.isfinite(poses).all():  # every column, the hand and face joints not used too
        bad = np.argwhere(~np.isfinite(poses))[0]
        raise PoseFileError(f"{name}: 'poses' contains NaN or infinity (first at frame {bad[0]}, value {bad[1]})")
    poses = poses[:, :72]
    trans = None
    if "trans" in data:
        trans = _numbers(data, "trans", name, f"({len(poses)}, 3) metres")
        if trans.shape != (len(poses), 3):
            raise PoseFileError(f"{name}: 'trans' must be ({len(poses)}, 3) to match 'poses', got {trans.shape}")
        if not np.isfinite(trans).all():
            raise PoseFileError(f"{name}: 'trans' contains NaN or infinity")
    fps = default_fps
    for k in FPS_KEYS:
        if k in data:
            v = data[k].reshape(-1)
            if v.dtype.kind not in "biuf" or v.size != 1 or not np.isfinite(v[0]) or not 0 < float(v[0]) <= 1000:
                raise PoseFileError(f"{name}: '{k}' must be a frame rate in (0, 1000], got {data[k]!r}")
            fps = float(v[0])
            break
    return PoseSequence(poses, trans, fps, path)


def _slerp(q0, q1, t):
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.sin(theta)
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1, s))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _quat_to_matrix(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


def resample(seq: PoseSequence, fps: float, start: float = 0.0, duration: float | None = None) -> PoseSequence:
    """The sequence at another frame rate: joint rotations by quaternion slerp, translation
    linearly, over the same duration (first frame kept); or only the part from ``start``
    seconds for ``duration`` seconds (default: to the end), its first frame at ``start``.

    Args:
        seq: poses (F, 72) radians, trans (F, 3) metres or None, at ``seq.fps``.
        fps: the frame rate wanted, frames/s.
        start: seconds after the sequence's first frame, 0 to its duration ((F - 1) / seq.fps).
        duration: seconds to keep (cut at the sequence's end), or None: to the end.
    Returns:
        floor(kept seconds * fps) + 1 frames at ``fps``.
    """
    F = len(seq.poses)
    whole = (F - 1) / seq.fps
    if not 0.0 <= start <= whole + 1e-9:
        raise InputError(f"start {start:g} s is outside the sequence (0 to {whole:g} s)")
    if duration is not None and not duration >= 0:
        raise InputError(f"duration {duration:g} s must be 0 or more")
    if start == 0.0 and duration is None and (abs(seq.fps - fps) < 1e-9 or F == 1):
        return PoseSequence(seq.poses.copy(), None if seq.trans is None else seq.trans.copy(), fps, seq.source)
    end = whole if duration is None else min(whole, start + duration)
    n = int(np.floor((end - start) * fps + 1e-9)) + 1
    t = start * seq.fps + np.arange(n) / fps * seq.fps  # positions in source frames
    i0 = np.clip(np.floor(t).astype(int), 0, F - 1)
    i1 = np.clip(i0 + 1, 0, F - 1)
    a = (t - i0)[:, None, None]
    q = matrix_to_quaternion(axis_angle_to_matrix(seq.poses.reshape(F, 24, 3)))
    qi = _slerp(q[i0], q[i1], a)
    poses = matrix_to_axis_angle(_quat_to_matrix(qi)).reshape(n, 72)
    trans = None
    if seq.trans is not None:
        trans = seq.trans[i0] * (1 - a[:, :, 0]) + seq.trans[i1] * a[:, :, 0]
    return PoseSequence(poses, trans, fps, seq.source)
