"""Procedural SMPL-style motions: 72-d axis-angle pose sequences at 30 fps, deterministic by seed.

Convention (SMPL): one axis-angle vector per joint, relative to its parent, about the axes of the
SMPL frame (Y up, the body faces +Z, +X is the body's left); the rest pose (all zeros) is a
T-pose. Checked on the default body:

* ``+x`` at a knee folds the shin backwards; ``-x`` at a hip swings the thigh forwards;
  ``+z`` / ``-z`` at L_Hip / R_Hip spreads the leg outwards;
* ``+z`` at L_Shoulder raises the left arm, ``-z`` at R_Shoulder the right one, so a natural
  standing pose has ``L_Shoulder z ≈ -1.2`` and ``R_Shoulder z ≈ +1.2``;
* ``-y`` at L_Elbow (``+y`` at R_Elbow) flexes the elbow (forearm forwards for a lowered arm);
* ``+x`` at Spine1/2/3 bends the torso forwards, ``y`` twists it, ``z`` bends it sideways.

The root (Pelvis) rotation is kept exactly zero: CAPE does not condition on it, and garment
effects that depend on gravity would otherwise depend on something the network cannot see.

Every generator takes a :class:`Params` drawer (a ``numpy.random.Generator`` plus the split) and
the number of frames, and returns ``(poses (T, 72), params dict)``; all results are clamped to
:data:`LIMITS` (per joint, per axis-angle component, SMPL frame).

Train / test rule (see :func:`sample_motions`):

1. different random streams: train uses ``SeedSequence([seed, 0, k])``, test
   ``SeedSequence([seed, 1, k])`` for sequence ``k``;
2. held-out parameter ranges: every scalar motion parameter drawn with
   :meth:`Params.uniform` maps a unit variable ``u`` onto its range; train draws ``u`` outside
   ``[0.4, 0.6)``, test draws ``u`` inside it, so every test motion differs from every training
   motion in each of its continuous parameters (speeds, amplitudes, depths, ...);
3. generators used only for test: ``jumping_jack`` and ``punch`` (:data:`TEST_ONLY`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cape_addon.core.body import SMPL_JOINT_NAMES, mirror_smpl_pose
from cape_addon.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

FPS = 30.0
J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
HELD_OUT = (0.4, 0.6)  # unit-interval band of every continuous parameter reserved for test

# ----------------------------------------------------------------------------------- limits
# Per joint, axis-angle component limits (lo, hi) for x, y, z in the SMPL frame, radians.
# Left side and centre joints; right-side limits are their mirror images ((x, y, z) -> (x, -y, -z)).
_LIMITS_LEFT = {
    "Pelvis": ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)),
    "L_Hip": ((-2.3, 0.8), (-0.7, 0.7), (-0.5, 1.0)),
    "Spine1": ((-0.45, 0.8), (-0.45, 0.45), (-0.4, 0.4)),
    "L_Knee": ((0.0, 2.5), (-0.15, 0.15), (-0.15, 0.15)),
    "Spine2": ((-0.4, 0.7), (-0.4, 0.4), (-0.35, 0.35)),
    "L_Ankle": ((-0.7, 0.9), (-0.35, 0.35), (-0.35, 0.35)),
    "Spine3": ((-0.4, 0.6), (-0.4, 0.4), (-0.35, 0.35)),
    "L_Foot": ((-0.4, 0.4), (-0.2, 0.2), (-0.2, 0.2)),
    "Neck": ((-0.6, 0.8), (-0.9, 0.9), (-0.5, 0.5)),
    "L_Collar": ((-0.35, 0.35), (-0.5, 0.5), (-0.35, 0.6)),
    "Head": ((-0.5, 0.6), (-0.8, 0.8), (-0.4, 0.4)),
    "L_Shoulder": ((-1.6, 1.6), (-2.2, 1.4), (-2.0, 1.8)),
    "L_Elbow": ((-0.8, 0.8), (-2.6, 0.05), (-0.3, 0.3)),
    "L_Wrist": ((-0.8, 0.8), (-0.6, 0.6), (-0.9, 0.9)),
    "L_Hand": ((-0.4, 0.4), (-0.4, 0.4), (-0.4, 0.4)),
}


def _build_limits() -> np.ndarray:
    lim = np.zeros((24, 3, 2))
    for name, rows in _LIMITS_LEFT.items():
        lim[J[name]] = rows
        if name.startswith("L_"):
            r = np.array(rows)
            m = r.copy()
            m[1:] = -r[1:, ::-1]  # y, z negate (bounds swap)
            lim[J["R_" + name[2:]]] = m
    return lim


#: (24, 3, 2) lower/upper bounds of each axis-angle component, SMPL frame, radians.
LIMITS = _build_limits()


def clamp_to_limits(poses: np.ndarray) -> np.ndarray:
    """Clamp (..., 72) axis-angle poses component-wise to :data:`LIMITS`."""
    p = np.asarray(poses, dtype=np.float64).reshape(poses.shape[:-1] + (24, 3))
    return np.clip(p, LIMITS[..., 0], LIMITS[..., 1]).reshape(poses.shape)


def within_limits(poses: np.ndarray, tol: float = 1e-9) -> bool:
    p = np.asarray(poses).reshape(-1, 24, 3)
    return bool(((p >= LIMITS[..., 0] - tol) & (p <= LIMITS[..., 1] + tol)).all())


# ------------------------------------------------------------------------------ helpers
def _rx(a):
    a = np.asarray(a, dtype=np.float64)
    return axis_angle_to_matrix(np.stack([a, 0 * a, 0 * a], -1))


def _ry(a):
    a = np.asarray(a, dtype=np.float64)
    return axis_angle_to_matrix(np.stack([0 * a, a, 0 * a], -1))


def _rz(a):
    a = np.asarray(a, dtype=np.float64)
    return axis_angle_to_matrix(np.stack([0 * a, 0 * a, a], -1))


def _swing(d: np.ndarray, rest=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(T, 3) target directions → (T, 3, 3) smallest rotations taking ``rest`` to them."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    a = np.broadcast_to(np.asarray(rest, dtype=np.float64), d.shape)
    axis = np.cross(a, d)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * d, -1, keepdims=True)
    ang = np.arctan2(s, c)
    safe = np.where(s < 1e-9, 1.0, s)
    aa = np.where(s < 1e-9, 0.0, axis / safe * ang)
    return axis_angle_to_matrix(aa)


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def bump(u):
    """0 → 1 → 0 over u ∈ [0, 1], smooth (sin² window)."""
    return np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2


def arm_direction(side: str, abduction, flexion):
    """Upper-arm direction in the SMPL frame: start hanging straight down, raise it sideways by
    ``abduction`` (π/2: horizontal, the T-pose; π: overhead), then swing that about the body's
    left-right axis by ``flexion`` (positive: forwards; for a hanging arm π/2 points forwards)."""
    a = np.asarray(abduction, dtype=np.float64)
    f = np.asarray(flexion, dtype=np.float64)
    sx = 1.0 if side == "L" else -1.0
    return np.stack([sx * np.sin(a) * np.ones_like(f), -np.cos(a) * np.cos(f), np.cos(a) * np.sin(f)], -1)


class Params:
    """Parameter drawer: continuous parameters avoid (train) or use (test) the held-out band."""

    def __init__(self, rng: np.random.Generator, split: str):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        self.rng = rng
        self.split = split
        self.drawn: dict = {}
        self.units: dict = {}  # the unit variable behind each continuous parameter
        #: seconds the cycles of a motion spread over its clip (a squat, an arm raise) take (None: the clip's length)
        self.clip_s: float | None = None

    def span(self, t: np.ndarray) -> float:
        """Seconds the cycles of a clip-spread motion with times ``t`` are spread over."""
        return self.clip_s if self.clip_s is not None else max(float(t[-1]), 1e-6)

    def unit(self) -> float:
        lo, hi = HELD_OUT
        if self.split == "test":
            return float(lo + (hi - lo) * self.rng.random())
        u = self.rng.random() * (1.0 - (hi - lo))
        return float(u if u < lo else u + (hi - lo))

    def uniform(self, name: str, lo: float, hi: float) -> float:
        u = self.unit()
        v = lo + (hi - lo) * u
        self.drawn[name] = round(v, 5)
        self.units[name] = u
        return v

    def choice(self, name: str, options):
        v = options[int(self.rng.integers(len(options)))]
        self.drawn[name] = v
        return v

    def phase(self, name: str) -> float:
        """A phase in [0, 2π), not held out (a shifted copy of a motion is not a new motion)."""
        v = float(self.rng.random() * 2 * np.pi)
        self.drawn[name] = round(v, 5)
        return v


class Pose:
    """(T, 24, 3, 3) local rotations in the SMPL frame, built joint by joint."""

    def __init__(self, T: int):
        self.T = T
        self.R = np.tile(np.eye(3), (T, 24, 1, 1))

    def set(self, joint: str, R):
        self.R[:, J[joint]] = np.broadcast_to(R, (self.T, 3, 3))

    def pre(self, joint: str, R):
        """Left-multiply an extra rotation (applied after the existing one, parent frame)."""
        self.R[:, J[joint]] = np.broadcast_to(R, (self.T, 3, 3)) @ self.R[:, J[joint]]

    def axis_angle(self) -> np.ndarray:
        p = matrix_to_axis_angle(self.R).reshape(self.T, 72)
        p[:, 0:3] = 0.0
        return clamp_to_limits(p)


def _t(T: int) -> np.ndarray:
    return np.arange(T) / FPS


def _ones(T):
    return np.ones(T)


# ----------------------------------------------------------------------- standing base
def _base(p: Params, T: int) -> tuple[Pose, dict]:
    """A relaxed standing pose with random small variations (arms lowered ~1.2 rad from the
    T-pose, elbows slightly bent). ``ctx`` holds the arm parameters for the generators."""
    P = Pose(T)
    ctx = {}
    for side, s in (("L", 1.0), ("R", -1.0)):
        ctx[f"abd_{side}"] = np.pi / 2 - p.uniform(f"arm_down_{side}", 1.0, 1.35)
        ctx[f"flex_{side}"] = p.uniform(f"arm_fwd_{side}", -0.12, 0.25)
        ctx[f"elbow_{side}"] = p.uniform(f"elbow_rest_{side}", 0.05, 0.45)
        _set_arm(P, side, ctx[f"abd_{side}"], ctx[f"flex_{side}"], ctx[f"elbow_{side}"])
        P.set(f"{side}_Hip", _rz(s * p.uniform(f"hip_abd_{side}", -0.05, 0.1) * _ones(T)))
        P.set(f"{side}_Knee", _rx(p.uniform(f"knee_rest_{side}", 0.0, 0.12) * _ones(T)))
    lean = p.uniform("spine_lean", -0.06, 0.1)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.set(j, _rx(lean / 3 * _ones(T)))
    return P, ctx


def _set_arm(P: Pose, side: str, abd, flex, elbow, twist=0.0):
    """Shoulder from :func:`arm_direction` (plus a twist about the arm), elbow flexion."""
    s = 1.0 if side == "L" else -1.0
    T = P.T
    abd = np.broadcast_to(abd, (T,))
    flex = np.broadcast_to(flex, (T,))
    R = _swing(arm_direction(side, abd, flex), rest=(s, 0.0, 0.0)) @ _rx(s * np.broadcast_to(twist, (T,)))
    P.set(f"{side}_Shoulder", R)
    P.set(f"{side}_Elbow", _ry(-s * np.broadcast_to(elbow, (T,))))


def _cyc(p: Params, T: int, name="cycles", lo=0.5, hi=1.3):
    """0 → 1 → 0 raised-cosine cycles over the clip, with a random count and phase."""
    t = _t(T)
    reps = p.uniform(name, lo, hi)
    ph = p.phase("phase")
    return 0.5 - 0.5 * np.cos(2 * np.pi * reps * t / p.span(t) + ph)


# ------------------------------------------------------------------------- generators
def _cycle(p: Params, T: int, hz: tuple[float, float], **ranges):
    """The start of a cyclic motion: the base pose ``P`` (and its drawn arm angles ``c``), the
    cycle's phase ``ph`` (T,) radians at a frequency drawn from ``hz``, and the named parameters
    drawn from their (lo, hi) ranges, in this order (the frequency, the parameters, the phase)."""
    t = _t(T)
    P, c = _base(p, T)
    f = p.uniform("cycle_hz", *hz)
    v = {name: p.uniform(name, lo, hi) for name, (lo, hi) in ranges.items()}
    return P, c, 2 * np.pi * f * t + p.phase("phase"), v


def _stride(P, ph: np.ndarray, legs, arm) -> None:
    """Both sides of a gait at the phase ``ph`` (T,) radians, the right half a cycle after the
    left: ``legs(q, s)`` gives the (hip, knee, ankle) rotations (T, 3, 3) at the side's phase
    ``q`` (``s``: +1 left, −1 right), ``arm(side, q)`` sets that side's arm."""
    for side, s, off in (("L", 1.0, 0.0), ("R", -1.0, np.pi)):
        q = ph + off
        for joint, rot in zip(("Hip", "Knee", "Ankle"), legs(q, s)):
            P.set(f"{side}_{joint}", rot)
        arm(side, q)


def gen_walk(p: Params, T: int):
    P, c, ph, v = _cycle(p, T, (0.75, 1.1), hip_amp=(0.25, 0.55), knee_amp=(0.5, 1.0), arm_swing=(0.15, 0.6))
    A_h, A_k, A_a = v["hip_amp"], v["knee_amp"], v["arm_swing"]
    _stride(P, ph, lambda q, s: (_rx(-A_h * np.sin(q)) @ _rz(s * 0.04 * _ones(T)),
                                 _rx(0.08 + A_k * np.clip(np.sin(q + 1.3), 0, None) ** 1.5), _rx(0.2 * np.sin(q - 0.6))),
            lambda side, q: _set_arm(P, side, c[f"abd_{side}"], c[f"flex_{side}"] + A_a * np.sin(q + np.pi),
                                     c[f"elbow_{side}"] + 0.3 * A_a * (1 + np.sin(q + np.pi))))
    tw = 0.08 * np.sin(ph)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _ry(tw))
    P.set("Neck", _ry(-1.5 * tw))
    return P.axis_angle()


def gen_run(p: Params, T: int):
    P, _, ph, v = _cycle(p, T, (1.2, 1.6), hip_amp=(0.45, 0.8), knee_amp=(1.0, 1.7), arm_swing=(0.4, 0.8),
                         lean=(0.05, 0.3), elbow=(1.1, 1.7))
    A_h, A_k, A_a, lean, elbow = v["hip_amp"], v["knee_amp"], v["arm_swing"], v["lean"], v["elbow"]
    _stride(P, ph, lambda q, s: (_rx(-0.15 - A_h * np.sin(q)) @ _rz(s * 0.05 * _ones(T)),
                                 _rx(0.3 + A_k * (0.5 + 0.5 * np.sin(q + 1.4)) ** 1.3), _rx(0.3 * np.sin(q - 0.5))),
            lambda side, q: _set_arm(P, side, 0.3, 0.35 + lean + A_a * np.sin(q + np.pi), elbow + 0.2 * np.sin(q)))
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(lean / 3 * _ones(T)) @ _ry(0.1 * np.sin(ph)))
    P.set("Neck", _rx(-lean * 0.7 * _ones(T)))
    return P.axis_angle()


def gen_jump(p: Params, T: int):
    t = _t(T)
    P, c = _base(p, T)
    dur = p.uniform("duration_s", 1.5, 2.2)
    t0 = p.uniform("start_s", -0.4, 0.2)
    depth = p.uniform("crouch", 0.4, 1.0)
    arms = p.uniform("arm_swing", 1.0, 2.6)
    tuck = p.uniform("tuck", 0.1, 0.7)
    u = (t - t0) / dur
    crouch = bump(u / 0.35) + 0.8 * bump((u - 0.6) / 0.4)  # before take-off and at landing
    air = bump((u - 0.35) / 0.27)
    up = smoothstep((u - 0.2) / 0.2) * (1 - smoothstep((u - 0.55) / 0.3))
    for side, s in (("L", 1.0), ("R", -1.0)):
        P.set(f"{side}_Hip", _rx(-depth * crouch - tuck * air) @ _rz(s * 0.06 * _ones(T)))
        P.set(f"{side}_Knee", _rx(0.05 + 1.5 * depth * crouch + 1.4 * tuck * air))
        P.set(f"{side}_Ankle", _rx(-0.45 * depth * crouch + 0.5 * air))
        _set_arm(P, side, c[f"abd_{side}"], c[f"flex_{side}"] + arms * up - 0.5 * crouch * (1 - up),
                 c[f"elbow_{side}"] + 0.3 * crouch)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(0.18 * depth * crouch - 0.05 * air))
    return P.axis_angle()


def gen_squat(p: Params, T: int):
    P, c = _base(p, T)
    w = _cyc(p, T, "cycles", 0.5, 1.4)
    depth = p.uniform("depth", 0.6, 1.8)
    arm_fwd = p.uniform("arm_forward", 0.0, 1.0)
    lean = p.uniform("lean", 0.15, 0.5)
    for side, s in (("L", 1.0), ("R", -1.0)):
        P.set(f"{side}_Hip", _rx(-depth * w) @ _rz(s * 0.15 * _ones(T)))
        P.set(f"{side}_Knee", _rx(0.05 + 1.35 * depth * w))
        P.set(f"{side}_Ankle", _rx(-0.35 * depth * w))
        a = arm_fwd * w
        _set_arm(P, side, c[f"abd_{side}"] * (1 - 0.6 * a), c[f"flex_{side}"] + a * (np.pi / 2 - c[f"flex_{side}"]),
                 c[f"elbow_{side}"] + 0.3 * w)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(lean * depth * w / 3))
    P.set("Neck", _rx(-0.5 * lean * depth * w))
    return P.axis_angle()


def gen_lunge(p: Params, T: int):
    """Left leg forward; the right-leg variant is the mirror image (``side`` = R)."""
    P, _ = _base(p, T)
    w = _cyc(p, T, "cycles", 0.5, 1.2)
    depth = p.uniform("depth", 0.6, 1.3)
    arms = p.choice("arms", ["down", "hips"])
    P.set("L_Hip", _rx(-1.2 * depth * w) @ _rz(0.05 * _ones(T)))
    P.set("L_Knee", _rx(0.05 + 1.4 * depth * w))
    P.set("L_Ankle", _rx(-0.3 * depth * w))
    P.set("R_Hip", _rx(0.35 * depth * w) @ _rz(-0.05 * _ones(T)))
    P.set("R_Knee", _rx(0.05 + 1.3 * depth * w))
    P.set("R_Ankle", _rx(0.4 * depth * w))
    if arms == "hips":
        for side in ("L", "R"):
            _set_arm(P, side, 0.75, -0.35, 1.7)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(-0.04 * depth * w))
    return P.axis_angle()


def _arm_raise(p: Params, T: int, mode: str):
    t = _t(T)
    P, c = _base(p, T)
    reps = p.uniform("cycles", 0.5, 1.3)
    if mode == "front":
        top = p.uniform("top", 1.2, 2.7)  # flexion at the top (π/2 = horizontal forwards)
    elif mode == "side":
        top = p.uniform("top", 1.2, 2.7)  # abduction at the top (π/2 = horizontal sideways)
    else:
        top = p.uniform("top", 2.6, 3.0)  # overhead, in front of the head
    which = p.choice("arms", ["both", "left", "right", "alternate"])
    elbow = p.uniform("elbow", 0.0, 0.5) if mode != "overhead" else p.uniform("elbow", 0.0, 1.3)
    ph = p.phase("phase")
    base = 2 * np.pi * reps * t / p.span(t) + ph
    for side, s in (("L", 1.0), ("R", -1.0)):
        if (which == "right" and side == "L") or (which == "left" and side == "R"):
            continue
        q = base + (np.pi if (which == "alternate" and side == "R") else 0.0)
        w = 0.5 - 0.5 * np.cos(q)
        a0, f0 = c[f"abd_{side}"], c[f"flex_{side}"]
        if mode == "front":
            abd, flex = a0 * (1 - 0.5 * w), f0 + w * (top - f0)
        elif mode == "side":
            abd, flex = a0 + w * (top - a0), f0 * (1 - w)
        else:
            abd, flex = a0 + w * (0.35 - a0), f0 + w * (top - f0)
        _set_arm(P, side, abd, flex, c[f"elbow_{side}"] + w * elbow)
        P.set(f"{side}_Collar", _rz(s * 0.25 * w * max(0.0, top - 1.6) / 1.4))
    if mode == "overhead":
        for j in ("Spine2", "Spine3"):
            P.pre(j, _rx(-0.05 * (0.5 - 0.5 * np.cos(base))))
    return P.axis_angle()


def gen_arm_raise_front(p, T):
    return _arm_raise(p, T, "front")


def gen_arm_raise_side(p, T):
    return _arm_raise(p, T, "side")


def gen_arm_raise_overhead(p, T):
    return _arm_raise(p, T, "overhead")


def gen_reach(p: Params, T: int):
    """The left arm reaches to a target (mirrored for the right), the torso leans with it."""
    t = _t(T)
    P, c = _base(p, T)
    abd_t = p.uniform("target_abduction", 0.1, 1.6)
    flex_t = p.uniform("target_flexion", 0.4, 2.5)
    dur = p.uniform("duration_s", 0.8, 1.8)
    lean = p.uniform("lean", 0.0, 0.5)
    t0 = p.uniform("start_s", -0.1, 0.5)
    u = np.clip((t - t0) / dur, 0, 1)
    w = bump(u)
    abd = c["abd_L"] + w * (abd_t - c["abd_L"])
    flex = c["flex_L"] + w * (flex_t - c["flex_L"])
    elbow = (c["elbow_L"] + 0.6 * np.sin(np.pi * u) ** 2) * (1 - 0.8 * smoothstep((u - 0.2) / 0.3) * (1 - smoothstep((u - 0.7) / 0.3)))
    _set_arm(P, "L", abd, flex, elbow)
    P.set("L_Collar", _rz(0.25 * w * smoothstep((flex_t - 1.2) / 1.2)) @ _ry(-0.2 * w))
    fwd = np.sin(min(flex_t, np.pi / 2)) * (1 - abd_t / 2)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(lean * w * fwd / 3) @ _rz(-lean * w * (abd_t / 1.6) / 4) @ _ry(0.3 * lean * w / 3))
    return P.axis_angle()


def gen_torso_twist(p: Params, T: int):
    t = _t(T)
    P, c = _base(p, T)
    amp = p.uniform("twist", 0.5, 1.1)
    f = p.uniform("cycle_hz", 0.3, 0.9)
    arms = p.choice("arms", ["down", "chest", "out"])
    ph = 2 * np.pi * f * t + p.phase("phase")
    tw = amp * np.sin(ph)
    for j, k in (("Spine1", 0.3), ("Spine2", 0.35), ("Spine3", 0.35)):
        P.pre(j, _ry(k * tw))
    P.set("Neck", _ry(-0.3 * tw))
    for side, s in (("L", 1.0), ("R", -1.0)):
        if arms == "chest":
            _set_arm(P, side, 0.25 + 0.1 * s * np.sin(ph), 1.35, 1.9)
        elif arms == "out":
            _set_arm(P, side, 1.4, 0.1, 0.3)
        else:
            _set_arm(P, side, c[f"abd_{side}"] + 0.15 * amp * (1 + s * np.sin(ph)),
                     c[f"flex_{side}"] - s * 0.4 * amp * np.sin(ph + 0.3), c[f"elbow_{side}"])
    return P.axis_angle()


def gen_torso_bend(p: Params, T: int):
    P, c = _base(p, T)
    mode = p.choice("mode", ["forward", "side", "back", "forward"])
    amp = p.uniform("amount", 0.5, 1.6) if mode == "forward" else p.uniform("amount", 0.3, 0.9)
    w = _cyc(p, T, "cycles", 0.5, 1.2)
    b = amp * w
    for j, k in (("Spine1", 0.4), ("Spine2", 0.33), ("Spine3", 0.27)):
        if mode == "forward":
            P.pre(j, _rx(k * b))
        elif mode == "back":
            P.pre(j, _rx(-0.8 * k * b))
        else:
            P.pre(j, _rz(k * b))
    if mode == "forward":  # the arms keep hanging: swing them forwards as the torso bends
        for side in ("L", "R"):
            _set_arm(P, side, c[f"abd_{side}"], c[f"flex_{side}"] + 0.9 * b, c[f"elbow_{side}"])
            P.pre(f"{side}_Knee", _rx(0.15 * b))
        P.set("Neck", _rx(-0.4 * b))
    elif mode == "side":  # the arms keep clear of the thighs
        for side in ("L", "R"):
            _set_arm(P, side, c[f"abd_{side}"] + 0.35 * b, c[f"flex_{side}"], c[f"elbow_{side}"])
    return P.axis_angle()


def gen_kick(p: Params, T: int):
    """A kick with the left leg (mirrored for the right): front, side or back."""
    t = _t(T)
    P, c = _base(p, T)
    mode = p.choice("mode", ["front", "side", "back"])
    height = p.uniform("height", 0.6, 1.7) if mode == "front" else p.uniform("height", 0.4, 0.9)
    dur = p.uniform("duration_s", 0.7, 1.4)
    t0 = p.uniform("start_s", 0.0, 0.5)
    u = (t - t0) / dur
    w = bump(u)
    chamber = bump(u / 0.7) * (1 - smoothstep((u - 0.3) / 0.3)) + 0.3 * bump((u - 0.5) / 0.5)
    if mode == "front":
        P.set("L_Hip", _rx(-height * w))
        P.set("L_Knee", _rx(0.05 + 1.6 * chamber))
    elif mode == "side":
        P.set("L_Hip", _rz(height * w) @ _rx(-0.2 * w))
        P.set("L_Knee", _rx(0.05 + 1.2 * chamber))
        for j in ("Spine1", "Spine2"):
            P.pre(j, _rz(0.15 * w))
    else:
        P.set("L_Hip", _rx(height * 0.6 * w))
        P.set("L_Knee", _rx(0.05 + 1.5 * chamber))
        for j in ("Spine1", "Spine2"):
            P.pre(j, _rx(0.15 * w))
    P.set("L_Ankle", _rx(0.4 * w))
    P.set("R_Knee", _rx(0.1 + 0.15 * w))
    for side, s in (("L", 1.0), ("R", -1.0)):
        _set_arm(P, side, c[f"abd_{side}"] + 0.6 * w, c[f"flex_{side}"] + 0.3 * w * s, c[f"elbow_{side}"] + 0.4 * w)
    return P.axis_angle()


def gen_sit(p: Params, T: int):
    """Sit down, stand up, or both, onto an imaginary chair."""
    t = _t(T)
    P, c = _base(p, T)
    mode = p.choice("mode", ["down_up", "down", "up"])
    depth = p.uniform("seat_depth", 1.2, 1.65)
    dur = p.uniform("duration_s", 0.9, 1.6)
    t0 = p.uniform("start_s", 0.0, 0.3)
    arms_fwd = p.uniform("arm_forward", 0.0, 0.9)
    u = np.clip((t - t0) / dur, 0, 1)
    if mode == "down":
        w = smoothstep(u)
    elif mode == "up":
        w = 1 - smoothstep(u)
    else:
        w = smoothstep(u / 0.45) * (1 - smoothstep((u - 0.55) / 0.45))
    trans = 4 * w * (1 - w)  # leaning forward while moving between standing and seated
    for side, s in (("L", 1.0), ("R", -1.0)):
        P.set(f"{side}_Hip", _rx(-depth * w) @ _rz(s * 0.12 * w))
        P.set(f"{side}_Knee", _rx(0.05 + depth * 1.05 * w))
        P.set(f"{side}_Ankle", _rx(-0.2 * w + 0.1 * w * w))
        _set_arm(P, side, c[f"abd_{side}"], c[f"flex_{side}"] + arms_fwd * trans * 1.2 + 0.3 * w,
                 c[f"elbow_{side}"] + 0.5 * w)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _rx(0.22 * trans + 0.03 * w))
    P.set("Neck", _rx(-0.3 * trans))
    return P.axis_angle()


def gen_random(p: Params, T: int):
    """Smooth random trajectories: a random key pose plus a few low-frequency sinusoids per
    degree of freedom, clamped to the limits."""
    t = _t(T)
    P, _ = _base(p, T)
    rest = P.axis_angle()[0].reshape(24, 3)
    energy = p.uniform("energy", 0.2, 1.0)
    rng = p.rng
    lo, hi = LIMITS[..., 0], LIMITS[..., 1]
    span = hi - lo
    # key pose: the standing pose moved a random fraction of the way to a random in-limit pose
    key = rest + energy * 0.35 * (lo + span * rng.random((24, 3)) - rest)
    traj = np.broadcast_to(key, (T, 24, 3)).copy()
    for _ in range(3):
        freq = rng.uniform(0.1, 0.8, (24, 3))
        phase = rng.uniform(0, 2 * np.pi, (24, 3))
        amp = rng.uniform(0, 1, (24, 3)) * span * 0.12 * energy
        traj += amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    for name in ("L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Hip", "R_Hip", "L_Knee", "R_Knee"):
        j = J[name]  # the big joints get one more, larger slow oscillation
        f = rng.uniform(0.2, 0.7, 3)
        traj[:, j] += span[j] * 0.2 * energy * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 3))
    traj[:, 0] = 0.0
    traj[:, [J["L_Foot"], J["R_Foot"], J["L_Hand"], J["R_Hand"]]] *= 0.3
    return clamp_to_limits(traj.reshape(T, 72))


# -------------------------------------------------------------------- test-only ones
def gen_jumping_jack(p: Params, T: int):
    """Test only: arms sideways overhead together with the legs spreading."""
    P, c, ph, v = _cycle(p, T, (0.6, 1.1), leg_spread=(0.2, 0.55), top=(2.2, 2.9))
    spread, top = v["leg_spread"], v["top"]
    w = 0.5 - 0.5 * np.cos(ph)
    for side, s in (("L", 1.0), ("R", -1.0)):
        P.set(f"{side}_Hip", _rz(s * spread * w) @ _rx(-0.1 * w))
        P.set(f"{side}_Knee", _rx(0.1 + 0.3 * (1 - w)))
        _set_arm(P, side, c[f"abd_{side}"] + w * (top - c[f"abd_{side}"]), c[f"flex_{side}"] * (1 - w),
                 c[f"elbow_{side}"] + 0.2 * w)
        P.set(f"{side}_Collar", _rz(s * 0.2 * w))
    return P.axis_angle()


def gen_punch(p: Params, T: int):
    """Test only: alternating forward punches with a torso twist and bent knees (boxing)."""
    P, _, ph, v = _cycle(p, T, (0.5, 1.0), reach=(0.6, 1.0), knees=(0.2, 0.6))
    reach, knees = v["reach"], v["knees"]
    for side, s, off in (("L", 1.0, 0.0), ("R", -1.0, np.pi)):
        w = np.clip(np.sin(ph + off), 0, None) ** 2 * reach
        _set_arm(P, side, 0.35 - 0.25 * w, 0.9 + 0.6 * w, 1.9 * (1 - w) + 0.2)
        P.set(f"{side}_Hip", _rx(-knees * 0.8 * _ones(T)) @ _rz(s * 0.1 * _ones(T)))
        P.set(f"{side}_Knee", _rx(knees * 1.3 * _ones(T)))
        P.set(f"{side}_Ankle", _rx(-knees * 0.4 * _ones(T)))
    tw = 0.3 * reach * np.sin(ph)
    for j in ("Spine1", "Spine2", "Spine3"):
        P.pre(j, _ry(-tw / 3) @ _rx(0.05 * _ones(T)))
    return P.axis_angle()


GENERATORS = {
    "walk": gen_walk, "run": gen_run, "jump": gen_jump, "squat": gen_squat, "lunge": gen_lunge,
    "arm_raise_front": gen_arm_raise_front, "arm_raise_side": gen_arm_raise_side,
    "arm_raise_overhead": gen_arm_raise_overhead, "reach": gen_reach,
    "torso_twist": gen_torso_twist, "torso_bend": gen_torso_bend, "kick": gen_kick, "sit": gen_sit,
    "random": gen_random, "jumping_jack": gen_jumping_jack, "punch": gen_punch,
}
#: Generators whose motion has a left/right choice: the result is mirrored for side "R".
SIDED = {"lunge", "reach", "kick"}
TEST_ONLY = ("jumping_jack", "punch")
#: Generator mix per split (a generator listed twice is drawn twice as often).
MIX = {
    "train": ("walk", "run", "jump", "squat", "lunge", "arm_raise_front", "arm_raise_side",
              "arm_raise_overhead", "reach", "torso_twist", "torso_bend", "kick", "sit",
              "random", "random", "walk"),
    "test": ("walk", "run", "jump", "squat", "lunge", "arm_raise_front", "arm_raise_side",
             "arm_raise_overhead", "reach", "torso_twist", "torso_bend", "kick", "sit", "random",
             "jumping_jack", "punch"),
}
SPLIT_ID = {"train": 0, "test": 1}


@dataclass
class Motion:
    name: str
    generator: str
    poses: np.ndarray  # (T, 72)
    params: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)  # unit variables of the continuous parameters


def make_motion(generator: str, rng: np.random.Generator, split: str, frames: int, clip_frames: int | None = None) -> Motion:
    """One motion of ``frames`` frames from a named generator with parameters drawn from ``rng``.
    ``clip_frames``: the clip length the cycles of a motion spread over its clip (squats, lunges,
    arm raises, torso bends; the others are functions of time) take (default ``frames``), so a
    longer motion continues the same cycles at the same speed."""
    p = Params(rng, split)
    if clip_frames is not None:
        p.clip_s = (clip_frames - 1) / FPS
    side = "L"
    if generator in SIDED:
        side = "L" if rng.random() < 0.5 else "R"
    poses = GENERATORS[generator](p, frames)
    if side == "R":
        poses = clamp_to_limits(mirror_smpl_pose(poses))
    params = dict(p.drawn)
    if generator in SIDED:
        params["side"] = side
    poses[:, 0:3] = 0.0
    return Motion(generator, generator, poses, params, dict(p.units))


def sample_motions(split: str, seed: int, n_sequences: int, frames: int = 54) -> list[Motion]:
    """``n_sequences`` motions of ``frames`` frames (30 fps) for a split; sequence ``k`` depends
    only on (split, seed, k). Generators cycle through :data:`MIX` in a per-round shuffled order
    so that every generator is used about equally often."""
    if split not in SPLIT_ID:
        raise ValueError(f"split must be one of {sorted(SPLIT_ID)}, got {split!r}")
    mix = MIX[split]
    out = []
    order: list[str] = []
    for k in range(n_sequences):
        rnd, pos = divmod(k, len(mix))
        if pos == 0:
            order = list(np.random.default_rng([seed, SPLIT_ID[split], 10_000 + rnd]).permutation(mix))
        gen = order[pos]
        rng = np.random.default_rng([seed, SPLIT_ID[split], k])
        m = make_motion(gen, rng, split, frames)
        m.name = f"{split}{k:04d}_{gen}"
        out.append(m)
    return out


def motion_library(split: str, seed: int, n_sequences: int, frames: int = 54) -> list[tuple[str, np.ndarray]]:
    """``[(name, poses (frames, 72))]`` for ``split`` ∈ {train, test}; see the module docstring
    for how test motions differ from training ones."""
    return [(m.name, m.poses) for m in sample_motions(split, seed, n_sequences, frames)]


def lowpass(x: np.ndarray, tau_s: float, fps: float) -> np.ndarray:
    """Causal exponential low-pass of ``x`` (T, ...) over its frames at ``fps`` frames/s, time
    constant ``tau_s`` seconds, starting at ``x[0]``: each frame reads only itself and earlier ones."""
    alpha = 1.0 - np.exp(-1.0 / (fps * tau_s))
    out = np.empty_like(x)
    acc = x[0].copy()
    for t in range(len(x)):
        acc = acc + alpha * (x[t] - acc)
        out[t] = acc
    return out
