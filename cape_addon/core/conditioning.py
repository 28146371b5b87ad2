"""Decoder inputs from a pose sequence: the pose condition and, for bundles that have one, the
motion window (numpy only).

A bundle's decoder may take, besides ``z``, the pose and the outfit, a **motion** input: what
the body did over a fixed past window ``[t − window_s, t]``. It is a pure function of the
animation inside that window (no state carried between frames), so any frame can be scrubbed,
baked alone or baked in a farm chunk and comes out the same, and a bake equals the preview.

The manifest declares it (``bundle.json["motion"]``, :class:`MotionSpec`)::

    {"window_s": 0.5, "rate": 15, "samples": 7, "root_scale_m": 0.1,
     "joints": [...the condition joints...],
     "layout": [["joint_angular_step", 7, 14, 3], ["root_linear_step", 7, 3]],
     "before_first_frame": "hold"}

Features of frame t (all in the **pelvis frame** of frame t where they are vectors of the
body's motion through space):

* ``joint_angular_step`` (samples, joints, 3): for k = 0 … samples − 1, the rotation each
  condition joint's local rotation turned through between the times ``t − (k + 1)Δ`` and
  ``t − kΔ`` (Δ = 1 / rate s), as an axis-angle vector (radians per Δ, in the joint's local
  frame): its angular velocity over the window, newest first; accelerations are the differences
  of neighbouring samples.
* ``root_linear_step`` (samples, 3): the root's (Pelvis) translation over the same intervals,
  rotated into the pelvis frame of frame t, divided by ``root_scale_m``: linear velocity (and,
  by differences, acceleration) of the body through space: runs, jumps, falls.

The gravity direction in the pelvis frame is not an input: the training data's root stays
upright, so it would be a constant the network never saw vary.

Times between frames are interpolated (rotations along the shortest arc, translations
linearly), so a 24 fps scene gives the model the same window as a 30 fps one. **Before the
first frame the first pose is held** (the body is taken as standing still in its first pose),
so the motion input of the first frame is zero and a frame whose window reaches before the
sequence sees the first pose there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .body import SMPL_JOINT_NAMES
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle
from .errors import CapeError, InputError

#: the largest window a manifest may declare (seconds) and the most samples in it
MAX_WINDOW_S = 5.0
MAX_SAMPLES = 64


class MotionSpecError(CapeError):
    """A manifest's motion declaration is malformed."""


@dataclass(frozen=True)
class MotionSpec:
    """A bundle's motion input (see the module docstring).

    Attributes:
        window_s: length of the past window, seconds.
        rate: window samples per second (Δ = 1 / rate).
        samples: intervals in the window (``samples / rate == window_s``).
        joints: the joints whose angular steps are features (the condition joints).
        root_scale_m: metres per unit of the root steps.
    """

    window_s: float
    rate: float
    samples: int
    joints: tuple[str, ...]
    root_scale_m: float = 0.1

    @property
    def size(self) -> int:
        """Length of the motion input per frame."""
        return self.samples * (3 * len(self.joints) + 3)

    def layout(self) -> list:
        return [["joint_angular_step", self.samples, len(self.joints), 3], ["root_linear_step", self.samples, 3]]

    def to_manifest(self) -> dict:
        return {"window_s": self.window_s, "rate": self.rate, "samples": self.samples, "joints": list(self.joints),
                "root_scale_m": self.root_scale_m, "layout": self.layout(), "size": self.size,
                "before_first_frame": "hold", "frame": "pelvis frame of the current frame; joint steps local"}

    @classmethod
    def from_manifest(cls, d: dict) -> "MotionSpec":
        """The spec of ``bundle.json["motion"]``; :class:`MotionSpecError` naming what is wrong."""
        if not isinstance(d, dict):
            raise MotionSpecError(f"'motion' must be an object, got {type(d).__name__}")
        try:
            window, rate, samples = float(d["window_s"]), float(d["rate"]), d["samples"]
            joints = tuple(str(j) for j in d["joints"])
            scale = float(d.get("root_scale_m", 0.1))
        except (KeyError, TypeError, ValueError) as e:
            raise MotionSpecError(f"'motion' needs window_s, rate, samples and joints ({e})") from None
        if not isinstance(samples, int) or isinstance(samples, bool) or not 1 <= samples <= MAX_SAMPLES:
            raise MotionSpecError(f"'motion.samples' must be an integer from 1 to {MAX_SAMPLES}, got {samples!r}")
        if not (np.isfinite(window) and 0 < window <= MAX_WINDOW_S):
            raise MotionSpecError(f"'motion.window_s' must be in (0, {MAX_WINDOW_S:g}] seconds, got {window!r}")
        if not (np.isfinite(rate) and rate > 0) or abs(samples / rate - window) > 1e-6:
            raise MotionSpecError(f"'motion': samples / rate ({samples} / {rate:g}) must equal window_s ({window:g})")
        unknown = [j for j in joints if j not in SMPL_JOINT_NAMES]
        if unknown or not joints:
            raise MotionSpecError(f"'motion.joints' must name SMPL joints, got {unknown or 'none'}")
        if not (np.isfinite(scale) and scale > 0):
            raise MotionSpecError(f"'motion.root_scale_m' must be positive, got {scale!r}")
        spec = cls(window, rate, samples, joints, scale)
        if "size" in d and d["size"] != spec.size:
            raise MotionSpecError(f"'motion.size' is {d['size']!r}, its layout gives {spec.size}")
        return spec

    def frames_back(self, fps: float) -> int:
        """How many frames before the current one the window reaches at ``fps`` frames/s."""
        return int(np.ceil(self.window_s * float(fps) - 1e-9))


def motion_spec(bundle) -> MotionSpec | None:
    """The :class:`MotionSpec` of a bundle (or a manifest dict), None for a pose-only bundle."""
    manifest = bundle if isinstance(bundle, dict) else bundle.manifest
    m = manifest.get("motion")
    return None if m is None else MotionSpec.from_manifest(m)


def _condition_joints(bundle) -> list[str]:
    manifest = bundle if isinstance(bundle, dict) else bundle.manifest
    return list(manifest["condition_joints"])


def _slerp(R0: np.ndarray, R1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """R0 exp(a log(R0ᵀ R1)) for (..., 3, 3) rotations and weights a (...)."""
    rel = matrix_to_axis_angle(np.swapaxes(R0, -1, -2) @ R1)
    return R0 @ axis_angle_to_matrix(rel * np.asarray(a)[..., None])


def sample_at(rot: np.ndarray, trans: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (..., J, 3, 3) and translations (..., 3) at fractional frame positions ``u``
    (any shape), clamped to the sequence (before the first frame: the first pose held)."""
    T = len(rot)
    u = np.clip(u, 0.0, T - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, T - 1)
    a = u - i0
    R0, R1 = rot[i0], rot[i1]
    exact = a < 1e-9
    R = np.where(exact[..., None, None, None], R0, _slerp(R0, R1, np.broadcast_to(a[..., None], R0.shape[:-2])))
    t = trans[i0] * (1 - a)[..., None] + trans[i1] * a[..., None]
    return R, t


def motion_features(spec: MotionSpec, rotmats: np.ndarray, translation: np.ndarray, fps: float,
                    frames: np.ndarray | None = None) -> np.ndarray:
    """The motion input (len(frames), spec.size) float32 of the given frames of a sequence.

    Args:
        rotmats: (T, 24, 3, 3) local rotations in the bundle frame (index 0, the Pelvis, is its
            rotation in the bundle frame).
        translation: (T, 3) root (Pelvis) translation, metres, bundle frame.
        fps: frames per second of the sequence.
        frames: which frames (default all), indices into the sequence.
    """
    rotmats = np.asarray(rotmats, np.float64)
    translation = np.asarray(translation, np.float64)
    T = len(rotmats)
    frames = np.arange(T) if frames is None else np.asarray(frames, np.int64)
    idx = [0] + [SMPL_JOINT_NAMES.index(j) for j in spec.joints]
    rot = rotmats[:, idx]  # (T, 1 + J, 3, 3): the pelvis, then the feature joints
    step = float(fps) / spec.rate  # frames per window interval
    u = frames[:, None] - step * np.arange(spec.samples + 1)[None]  # (F, S + 1), newest first
    R, t = sample_at(rot, translation, u)
    # joint steps: rotation from the older to the newer sample, local frame
    d = matrix_to_axis_angle(np.swapaxes(R[:, 1:, 1:], -1, -2) @ R[:, :-1, 1:])  # (F, S, J, 3)
    pelvis = rot[frames, 0]  # (F, 3, 3) pelvis orientation of the current frame
    v = np.einsum("fba,fsb->fsa", pelvis, t[:, :-1] - t[:, 1:]) / spec.root_scale_m  # (F, S, 3) = Pᵀ Δt
    out = np.concatenate([d.reshape(len(frames), -1), v.reshape(len(frames), -1)], axis=1)
    return out.astype(np.float32)


def condition_sequence(bundle, rotmats: np.ndarray, translation: np.ndarray | None, fps: float,
                       frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every decoder input but ``z`` and ``outfit``, for every frame of a pose sequence.

    Args:
        bundle: a :class:`cape_addon.core.bundle.Bundle` or its manifest (dict).
        rotmats: (T, 24, 3, 3) local rotations in the bundle frame (SMPL joint order).
        translation: (T, 3) root translation, metres, bundle frame (None: standing still).
        fps: frames per second of the sequence (> 0).
        frames: the frames wanted (indices; default every frame). The window of each still
            reads the frames before it.
    Returns:
        ``{"pose": (F, 9·J) float32}``, plus ``"motion": (F, size) float32`` when the bundle has
        a motion input.
    """
    rotmats = np.asarray(rotmats, np.float64)
    if rotmats.ndim != 4 or rotmats.shape[1:] != (24, 3, 3):
        raise InputError(f"rotmats must be (T, 24, 3, 3), got {rotmats.shape}")
    T = len(rotmats)
    if T == 0:
        raise InputError("the pose sequence is empty")
    translation = np.zeros((T, 3)) if translation is None else np.asarray(translation, np.float64)
    if translation.shape != (T, 3):
        raise InputError(f"translation must be ({T}, 3), got {translation.shape}")
    if not (np.isfinite(rotmats).all() and np.isfinite(translation).all()):
        raise InputError("the pose sequence contains NaN or infinity")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps!r}")
    sel = np.arange(T) if frames is None else np.asarray(frames, np.int64)
    joints = [SMPL_JOINT_NAMES.index(j) for j in _condition_joints(bundle)]
    R = rotmats[sel][:, joints]
    out = {"pose": R.reshape(len(sel), -1).astype(np.float32)}
    spec = motion_spec(bundle)
    if spec is not None:
        out["motion"] = motion_features(spec, rotmats, translation, fps, sel)
    return out
