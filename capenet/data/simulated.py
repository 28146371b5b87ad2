"""Training data from Blender's own cloth solver on the open body (``make simdata``).

    python -m capenet.data.simulated --out data/simulated [--jobs 2]          # simulate + pack
    python -m capenet.data.simulated --out data/simulated --chunk 3/8          # chunk 3 of 8 only (a farm task)
    python -m capenet.data.simulated --out data/simulated --pack               # pack the chunks
    python -m capenet.data.simulated --out data/simulated --grid docs/images/simulated_grid.png

Every sequence is one outfit instance (a top and a bottom cut from the body, :mod:`.cloth`, with
a style drawn per sequence: outline, looseness, thickness) on one procedural motion
(:mod:`.motions`). Blender (the ``bpy`` module, or ``blender -b``) simulates both garments as
separate cloth objects: an Armature modifier before the Cloth modifier pins the collar and
shoulders of the top and the waistband of the bottom to the skinned body, and a light collision
proxy of the body (the body coarsened to ~3,400 vertices, 2 mm out, under the same armature)
keeps the cloth outside. The garments settle for :data:`SETTLE` frames in the rest pose, the
body moves into the motion's first pose over :data:`TRANSITION` frames, then the motion plays.

Each recorded frame is mapped back to the body (:func:`cloth_to_displacements`): from every
body vertex that can carry cloth, a ray along the posed body normal meets the outermost garment
(only cloth cut from the vertex's own body part counts); the point it meets, at least
:data:`CLEARANCE` out, is unposed with the vertex's own skinning transform. So
``LBS(body.vertices + disp, rot)`` is the clothed posed surface, as the layout asks.

Sequences are simulated by worker processes into ``<out>/sequences/<phase>/<name>.npz``
(atomic writes; a rerun skips what exists: resumable, and chunks can run on separate machines)
and packed into the layout of :mod:`.layout` with three phases: ``train``, ``val`` (held-out
sequences of the training motion types, for checkpoint selection) and ``test`` (motion types
never trained on: :data:`TEST_MOTIONS`). ``meta.json`` records the plan, per-sequence quality
checks (nothing exploded, slipped off or left holes) and :func:`quasi_static` — how much of the
simulated motion no model of the current pose alone can explain.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

from cape_addon.core.body import Body, blend_transforms, forward_kinematics, pose_features, skin
from cape_addon.core.conditioning import sample_at
from cape_addon.core.npzio import load_npz, save_npz
from cape_addon.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

from . import motions as M
from .cloth import PART_MIN_WEIGHT, PARTS, ClothBase, cloth_settings, sample_cloth_style
from .layout import OUTFITS, SequenceSource, write_dataset
from .synthetic import DataSource

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_BODY = os.path.join(ROOT, "models", "bodies", "anny_default.npz")
SIM_VERSION = "blender-cloth-3"
FPS = 30
SETTLE = 10  # rest-pose frames before the motion (the garments drop onto the body)
TRANSITION = 16  # frames from the rest pose into the motion's first pose
DROP = 2  # frames dropped at the end (CAPE drops 2 at each end; here the start is the settled rest)
#: the first recorded frame (0-based): the last settled rest frame, so the transition into the
#: motion is recorded too and a frame's motion window never reaches before the recording
#: except into rest poses, which is what "hold the first pose" pads with
FIRST_RECORDED = SETTLE - 1
CLEARANCE = 0.002  # metres: the mapped cloth is at least this far out along the body normal
RAY_BACK = 0.01  # rays start this far inside the skin (cloth slightly inside still counts)
RAY_REACH = 0.08  # and reach this far out of it
GARMENT_REACH = 0.15  # a body vertex looks for a garment cut within this distance of it (rest pose)
PROXY_VERTICES = 3400
#: motion generators of the test split; training and validation never see them
TEST_MOTIONS = ("jumping_jack", "punch", "lunge", "reach")
TRAIN_MOTIONS = tuple(g for g in M.GENERATORS if g not in TEST_MOTIONS)
#: sequences per phase and motion frames per sequence (recorded: the last rest frame, the
#: TRANSITION and the motion less DROP frames at its end)
#: a third number is the phase's **speed replays**: replay j plays the motion of sequence j (its
#: motion, outfit and style) at the speed SPEEDS[j % 3], so that the same poses come with other
#: velocities and accelerations and the speed, not the motion type, explains what differs (make
#: eval's speed pairs); training has none by default: 36 were tried and taught the model no speed
#: response that carries to unseen motions (docs/evaluation.md, History), ``--replays train=36``;
#: a fourth number the phase's **repeats**: repeat j simulates sequence j again, the cloth
#: REPEAT_MASS heavier, so make eval measures the solver's own path noise (the test split only;
#: make eval keeps them out of every other measure)
DEFAULTS = {"train": (216, 40), "val": (8, 40, 8), "test": (16, 60, 8, 16)}
PHASE_ID = {"train": 0, "val": 2, "test": 1}
SPEEDS = (2.0, 0.5, 1.5)
REPLAY_K0 = 1000  # replay j is sequence REPLAY_K0 + j of its phase (its plan never depends on the counts)
REPEAT_K0 = 2000  # repeat j is sequence REPEAT_K0 + j of its phase
#: a repeat simulates its sequence again with the cloth's mass per vertex this much heavier (relative):
#: far below any difference of style (the styles' masses span 0.15–0.4 kg), so what differs between
#: the two is the solver's own path (make eval's noise floor, docs/evaluation.md)
REPEAT_MASS = 1e-3


# ================================================================================ the plan
@dataclass
class Plan:
    """What one sequence is: its phase, index, motion generator, frames and outfit."""

    phase: str
    k: int
    generator: str
    frames: int
    outfit: int
    seed: int
    speed: float = 1.0  # a speed replay plays the motion of sequence ``base`` this many times as fast
    base: int | None = None
    repeat: bool = False  # a repeat of sequence ``base``: its motion and garment, mass × (1 + REPEAT_MASS)

    @property
    def source_k(self) -> int:
        """The sequence whose motion streams and style this one draws (itself unless a replay)."""
        return self.k if self.base is None else self.base

    @property
    def name(self) -> str:
        tail = "" if self.base is None else "_repeat" if self.repeat else f"_x{self.speed:g}"
        return f"{self.phase}{self.k:04d}_{self.generator}_{OUTFITS[self.outfit]}{tail}"

    def key(self) -> str:
        """Changes whenever the sequence would come out differently (resume re-simulates it)."""
        fields = [SIM_VERSION, self.phase, self.k, self.generator, self.frames, self.outfit, self.seed]
        if self.base is not None:
            fields += [self.base, self.speed]
        if self.repeat:
            fields += ["repeat", REPEAT_MASS]
        return hashlib.sha256(json.dumps(fields).encode()).hexdigest()[:16]

    def motion(self) -> M.Motion:
        """The motion at its own speed: (frames − 1)·speed + 1 frames at 30 fps, which
        :meth:`retime` plays back in ``frames`` frames."""
        # validation draws training-type motions from its own streams, in the training ranges
        rng = np.random.default_rng([self.seed, PHASE_ID[self.phase], self.source_k])
        n = int(np.ceil((self.frames - 1) * self.speed - 1e-9)) + 1
        return M.make_motion(self.generator, rng, "test" if self.phase == "test" else "train", n,
                             None if self.base is None or self.repeat else self.frames)

    def retime(self, poses: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (n, 72) and root translations (n, 3) metres of :meth:`motion` played at
        ``speed``: frame i shows the motion at its frame i·speed (rotations interpolated along
        the shortest arc, translations linearly): ((frames, 72), (frames, 3))."""
        if self.base is None:
            return poses, trans
        u = np.arange(self.frames) * self.speed
        R, t = sample_at(axis_angle_to_matrix(poses.reshape(-1, 24, 3)), trans, u)
        return matrix_to_axis_angle(R).reshape(self.frames, 72), t

    def style(self):
        return sample_cloth_style(np.random.default_rng([self.seed, PHASE_ID[self.phase], self.source_k, 1]), self.outfit)


def plan(seed: int = 0, counts: dict | None = None) -> list[Plan]:
    """Every sequence of the dataset: generators cycle through the phase's motion types in a
    shuffled order per round, outfits through the four types in a shuffled order per block of 4.
    ``counts[phase]`` is (sequences, frames), (sequences, frames, speed replays) or (sequences,
    frames, speed replays, repeats); replay j (j < sequences) replays sequence j at
    SPEEDS[j % 3] as sequence REPLAY_K0 + j, repeat j simulates sequence j again (its motion and
    garment, the cloth :data:`REPEAT_MASS` heavier) as sequence REPEAT_K0 + j. Order: the
    sequences, their replays, their repeats."""
    counts = counts or DEFAULTS
    out = []
    for phase, (n, frames, *more) in counts.items():
        mix = TEST_MOTIONS if phase == "test" else TRAIN_MOTIONS
        order: list[str] = []
        own = []
        for k in range(n):
            rnd, pos = divmod(k, len(mix))
            if pos == 0:
                order = list(np.random.default_rng([seed, PHASE_ID[phase], 10_000 + rnd]).permutation(mix))
            outfit = int(np.random.default_rng([seed, PHASE_ID[phase], 20_000 + k // 4]).permutation(4)[k % 4])
            own.append(Plan(phase, k, order[pos], frames, outfit, seed))
        replays, repeats = (int(more[i]) if len(more) > i else 0 for i in (0, 1))
        for count, what in ((replays, "speed replays"), (repeats, "repeats")):
            if count > n:
                raise ValueError(f"{phase}: {count} {what} of only {n} sequences")
        out += own + [Plan(phase, REPLAY_K0 + j, own[j].generator, frames, own[j].outfit, seed,
                           SPEEDS[j % len(SPEEDS)], j) for j in range(replays)]
        out += [Plan(phase, REPEAT_K0 + j, own[j].generator, frames, own[j].outfit, seed, 1.0, j, True)
                for j in range(repeats)]
    return out


def sequence_path(out_dir: str, p: Plan) -> str:
    return os.path.join(out_dir, "sequences", p.phase, p.name + ".npz")


def full_poses(motion_poses: np.ndarray, motion_trans: np.ndarray | None = None):
    """(SETTLE + TRANSITION + T, 72): the rest pose, a smooth turn of every joint from the rest
    pose into the first motion pose (along the shortest rotation), then the motion. With
    ``motion_trans`` (T, 3) also the root translation of every frame (zero at rest, eased into
    the motion's first translation over the transition): ``(poses, trans)``."""
    first = axis_angle_to_matrix(motion_poses[0].reshape(24, 3))
    aa = matrix_to_axis_angle(first)
    ease = (np.arange(1, TRANSITION + 1) / TRANSITION)
    ease = ease * ease * (3 - 2 * ease)
    poses = np.concatenate([np.zeros((SETTLE, 72)), ease[:, None] * aa.reshape(1, 72), motion_poses])
    if motion_trans is None:
        return poses
    trans = np.concatenate([np.zeros((SETTLE, 3)), ease[:, None] * motion_trans[:1], motion_trans])
    return poses, trans


def root_translation(body: Body, generator: str, poses: np.ndarray, params: dict, fps: float = FPS) -> np.ndarray:
    """(T, 3) root (Pelvis) translation, metres, body frame, for a procedural motion (whose
    generators pose the joints only): the lower ankle is kept at its rest height (a squat or a
    sit lowers the pelvis, a walk bobs), walks and runs travel forwards at the speed their
    stride gives (four thigh swings of the leg's length per cycle), and a jump flies a ballistic
    arc (g = 9.81 m/s²) over the frames its legs leave the ground."""
    S = body.smpl_to_body
    up, fwd = S @ np.array([0.0, 1.0, 0.0]), S @ np.array([0.0, 0.0, 1.0])
    T = len(poses)
    rot = body.smpl_pose_to_rotmats(poses)
    G = forward_kinematics(body.joints, body.parents, rot)[:, :, :3, 3]  # (T, 24, 3) joint positions
    ank = [body.joint_names.index(n) for n in ("L_Ankle", "R_Ankle")]
    rest = (body.joints[ank] @ up).min()
    ground = rest - (G[:, ank] @ up).min(1)  # (T,) lift that keeps the lower ankle at rest height
    t = np.arange(T) / fps
    height = ground
    forward = np.zeros(T)
    if generator in ("walk", "run"):
        leg = float(np.linalg.norm(body.joints[body.joint_names.index("L_Hip")] - body.joints[ank[0]]))
        speed = 4 * leg * np.sin(params["hip_amp"]) * params["cycle_hz"] * (0.75 if generator == "run" else 1.0)
        forward = speed * t
    if generator == "jump":  # the flight of gen_jump: its "air" bump, u in [0.35, 0.62] of the jump
        u = (t - params["start_s"]) / params["duration_s"]
        s = (u - 0.35) / 0.27
        fly = (s > 0) & (s < 1)
        if fly.any():
            tau = 0.27 * params["duration_s"]
            i0, i1 = np.flatnonzero(fly)[[0, -1]]
            a = np.clip(s, 0, 1)
            base = ground[max(i0 - 1, 0)] * (1 - a) + ground[min(i1 + 1, T - 1)] * a
            height = np.where(fly, base + 0.5 * 9.81 * (a * tau) * (tau - a * tau), ground)
    return height[:, None] * up[None] + forward[:, None] * fwd[None]


# ================================================================================ mapping back
class BodyMapper:
    """Maps posed cloth back to rest-pose displacements of the body's vertices.

    The body vertices that can carry cloth are those of the garment model's candidate set (not
    head, hands, feet); each takes hits only on cloth triangles of the parts where it has at
    least ``PART_MIN_WEIGHT`` skinning weight, and only from garments cut within
    :data:`GARMENT_REACH` of it at rest.
    """

    def __init__(self, body: Body, base: ClothBase):
        import scipy.sparse as sp

        from cape_addon.core.geometry import VertexNormals

        self.body = body
        self.normals = VertexNormals(body.faces, body.n_vertices)
        self.cand = base.model.geom.idx
        pw = base.part_weights[self.cand]
        self.parts_of = [tuple(int(k) for k in np.flatnonzero(row >= PART_MIN_WEIGHT)) for row in pw]
        F = body.faces
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        n = body.n_vertices
        A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        self.adjacency = ((A + A.T) > 0).astype(np.float64).tocsr()

    def reach(self, garments) -> list[np.ndarray]:
        """Per garment, (len(cand),) bool: candidate vertices within GARMENT_REACH of the body
        points the garment was cut from (its :class:`cloth.Garment` sources), at rest."""
        from scipy.spatial import cKDTree

        out = []
        P = self.body.vertices[self.cand]
        for g in garments:
            src = np.einsum("vk,vkd->vd", g.src_weight, self.body.vertices[g.src_index])
            d, _ = cKDTree(src).query(P, distance_upper_bound=GARMENT_REACH)
            out.append(np.isfinite(d))
        return out

    def posed_body(self, rot: np.ndarray):
        """(V, 3) posed vertices, (V, 3) posed normals, (V, 4, 4) skinning transforms."""
        T = forward_kinematics(self.body.joints, self.body.parents, rot[None])[0]
        A = np.einsum("vj,jab->vab", self.body.weights, T)
        Vp = skin(self.body.vertices[None], self.body.weights, T[None])[0]
        return Vp, self.normals(Vp), A

    def cast(self, Vp: np.ndarray, Np: np.ndarray, garments, reach: list[np.ndarray]) -> np.ndarray:
        """(len(cand),) distance out of the skin (m) of the outermost garment along each candidate
        vertex's normal, NaN where the ray meets none of its own part's cloth."""
        import bpy  # noqa: F401  (mathutils comes with bpy)
        from mathutils.bvhtree import BVHTree

        length = RAY_BACK + RAY_REACH
        best = np.full(len(self.cand), -np.inf)
        O = (Vp[self.cand] - RAY_BACK * Np[self.cand]).tolist()
        D = Np[self.cand].tolist()
        for (P, F, part), near in zip(garments, reach):
            trees = {}
            for k in range(len(PARTS)):
                sel = F[part == k]
                if len(sel):
                    trees[k] = BVHTree.FromPolygons(P.tolist(), sel.tolist(), all_triangles=True)
            for i in np.flatnonzero(near):
                first = np.inf
                for k in self.parts_of[i]:
                    tree = trees.get(k)
                    if tree is not None:
                        hit = tree.ray_cast(O[i], D[i], length)
                        if hit[0] is not None and hit[3] < first:
                            first = hit[3]
                if first < np.inf and first > best[i]:
                    best[i] = first
        return np.where(np.isfinite(best), best - RAY_BACK, np.nan)

    def fill_holes(self, h: np.ndarray, expect: np.ndarray) -> tuple[np.ndarray, int]:
        """Close holes in the normal offsets ``h`` (V,) (NaN = no cloth): a connected patch of
        vertices without cloth that lies wholly inside the garments' rest coverage ``expect`` (V,)
        is skin poking through the cloth (the solver let it pass), not a hem that moved, so it
        gets the harmonic interpolation of the offsets around it. Returns (h, vertices filled)."""
        from scipy.sparse.csgraph import connected_components

        miss = np.isnan(h)
        idx = np.flatnonzero(miss)
        if not len(idx):
            return h, 0
        sub = self.adjacency[idx][:, idx]
        _, lab = connected_components(sub, directed=False)
        bare_outside = np.bincount(lab, weights=(~expect[idx]).astype(float))
        hole = idx[bare_outside[lab] == 0]
        if not len(hole):
            return h, 0
        h = h.copy()
        h[hole] = np.nanmean(h) if np.isfinite(h).any() else CLEARANCE
        A = self.adjacency[hole]
        deg = np.asarray(A.sum(1)).ravel()
        known = np.where(np.isnan(h), 0.0, h)
        for _ in range(200):  # Jacobi steps of the discrete Laplace equation on the hole
            known[hole] = (A @ known) / deg
        h[hole] = known[hole]
        return h, int(len(hole))

    def map_frame(self, rot: np.ndarray, garments: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  reach: list[np.ndarray], expect: np.ndarray) -> tuple[np.ndarray, dict]:
        """Displacements (V, 3) metres, rest pose, body frame, for one frame.

        Args:
            rot: (24, 3, 3) local rotations, body frame.
            garments: per garment (posed cloth vertices (n, 3), faces (m, 3), part per face (m,)).
            reach: :meth:`reach` of the garments.
            expect: (V,) bool, vertices well inside a garment at rest (:meth:`fill_holes`).
        Returns:
            (disp, counts of hits, holes filled, points lifted out of the skin).
        """
        Vp, Np, A = self.posed_body(rot)
        h = np.full(self.body.n_vertices, np.nan)
        h[self.cand] = self.cast(Vp, Np, garments, reach)
        hits = int(np.isfinite(h).sum())
        h, filled = self.fill_holes(h, expect)
        v = np.flatnonzero(np.isfinite(h))
        lifted = int((h[v] < CLEARANCE).sum())
        disp = np.zeros((self.body.n_vertices, 3))
        if len(v):
            point = Vp[v] + np.maximum(h[v], CLEARANCE)[:, None] * Np[v]
            Ainv = np.linalg.inv(A[v])
            rest = np.einsum("vab,vb->va", Ainv[:, :3, :3], point) + Ainv[:, :3, 3]
            disp[v] = rest - self.body.vertices[v]
        return disp, {"hits": hits, "holes": filled, "lifted": lifted}


# ================================================================================ simulation (bpy)
def _link_mesh(bpy, name, V, F, arm, weights, joint_names):
    from cape_addon.blender.io.body import skinned_mesh

    return skinned_mesh(bpy.context.scene.collection, name, V, F, arm, weights, joint_names, min_weight=1e-4, smooth=False)


class Simulator:
    """Builds one Blender scene per sequence and runs the cloth solver (needs ``bpy``)."""

    def __init__(self, body: Body, base: ClothBase | None = None):
        from ..mesh import DECIMATION_CACHE, cached_decimation

        self.body = body
        self.base = base or ClothBase(body)
        keep, faces = cached_decimation(body.vertices, body.faces, PROXY_VERTICES, DECIMATION_CACHE)
        self.proxy = (body.vertices[keep] + 0.001 * self.base.normals[keep], faces, body.weights[keep])
        self.mapper = BodyMapper(body, self.base)

    def run(self, p: Plan, log=print, on_frame=None) -> tuple[dict, dict]:
        """Simulate one planned sequence: (arrays pose, rot, disp, outfit of its sequence file;
        info: plan, style, cloth settings, quality checks, timings).

        ``on_frame(frame, pose (72,), cloth)``, if given, sees every simulated frame's raw cloth
        (per garment (vertices (n, 3) metres relative to the root, faces (m, 3), part per face))."""
        t0 = time.time()
        body = self.body
        style = p.style()
        top, bottom = self.base.garments(style)
        motion = p.motion()
        poses, trans = full_poses(*p.retime(motion.poses, root_translation(body, p.generator, motion.poses, motion.params)))
        nF = len(poses)
        settings = cloth_settings(style)
        if p.repeat:
            settings["mass"] *= 1 + REPEAT_MASS
        scn, objs = self._scene(top, bottom, settings, poses, trans)
        rot_all = body.smpl_pose_to_rotmats(poses)
        cu, cl = self.base.coverage(style)
        expect = np.maximum(cu, cl) > 0.9  # well inside a garment at rest
        reach = self.mapper.reach([top, bottom])
        disp, qa, t_sim, t_map = self._record(scn, objs, poses, trans, rot_all, expect, reach, on_frame)
        disp = np.stack(disp)[:len(disp) - DROP]
        keep = slice(FIRST_RECORDED, nF - DROP)
        mag = np.linalg.norm(disp, axis=-1)
        info = {"name": p.name, "plan_key": p.key(), "phase": p.phase, "index": p.k, "motion": p.generator,
                "motion_params": motion.params, "style": style.to_dict(), "cloth": settings,
                "garment_vertices": [len(top.vertices), len(bottom.vertices)],
                "max_disp_m": float(mag.max()), "expected_covered": int(expect.sum()),
                "hits_min": int(min(qa["hits"])), "holes_max": int(max(qa["holes"])),
                "lifted_mean": float(np.mean(qa["lifted"])),
                "sim_s": round(t_sim, 2), "map_s": round(t_map, 2), "total_s": round(time.time() - t0, 2),
                "simulated_frames": nF}
        log(f"{p.name}: {nF} frames simulated in {t_sim:.1f} s, mapped in {t_map:.1f} s; "
            f"max displacement {info['max_disp_m'] * 1000:.0f} mm, holes ≤ {info['holes_max']}")
        return {"pose": poses[keep].astype(np.float32), "rot": rot_all[keep].astype(np.float32),
                "trans": trans[keep].astype(np.float32), "disp": disp.astype(np.float32),
                "outfit": np.array([p.outfit], np.int32)}, info

    def _scene(self, top, bottom, settings: dict, poses: np.ndarray, trans: np.ndarray):
        """A fresh Blender scene: the rig keyframed with ``poses`` (T, 72) and root ``trans``
        (T, 3) metres, the collision proxy, and the two garments as cloth objects over frames
        1..T. Returns (scene, [(cloth object, garment), ...] top first)."""
        import bpy

        from cape_addon.blender.io.animate import keyframe_smpl_motion
        from cape_addon.blender.io.body import create_rigged_body

        body = self.body
        names = list(body.joint_names)
        nF = len(poses)
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scn = bpy.context.scene
        mesh, arm = create_rigged_body(bpy.context, body, names, "Body")
        bpy.data.objects.remove(mesh)
        Vp, Fp, Wp = self.proxy
        _collider(_link_mesh(bpy, "Proxy", Vp, Fp, arm, Wp, names))
        objs = [(_cloth_object(bpy, g, arm, names, settings, nF), g) for g in (top, bottom)]
        # the top collides with the bottom (after its own simulation), so a shirt hem stays
        # outside the waistband instead of passing through it
        _collider(objs[1][0])
        keyframe_smpl_motion(arm, poses, trans @ body.smpl_to_body, {n: n for n in names},
                             {n: body.joints[i] for i, n in enumerate(names)}, body.smpl_to_body, 1)
        scn.frame_start, scn.frame_end = 1, nF
        return scn, objs

    def _record(self, scn, objs, poses, trans, rot_all, expect, reach, on_frame):
        """Step the scene through every frame and map the recorded ones (from FIRST_RECORDED)
        back to the body: (displacements per recorded frame (V, 3) metres, per-frame mapping
        counts {hits, holes, lifted}, solver seconds, mapping seconds)."""
        import bpy

        first = FIRST_RECORDED
        disp, qa = [], {"hits": [], "holes": [], "lifted": []}
        t_sim = t_map = 0.0
        for f in range(1, len(poses) + 1):
            t1 = time.perf_counter()
            scn.frame_set(f)
            t_sim += time.perf_counter() - t1
            if f - 1 < first and on_frame is None:
                continue
            t1 = time.perf_counter()
            # the body travels (root translation): cloth relative to the root, as the mapping poses the body at the origin
            cloth = _evaluated_cloth(bpy, objs, trans[f - 1])
            if on_frame is not None:  # a look at the raw cloth (debugging, pictures)
                on_frame(f - 1, poses[f - 1], cloth)
                if f - 1 < first:
                    continue
            d, c = self.mapper.map_frame(rot_all[f - 1], cloth, reach, expect)
            disp.append(d)
            for k in qa:
                qa[k].append(c[k])
            t_map += time.perf_counter() - t1
        return disp, qa, t_sim, t_map


def _collider(ob) -> None:
    """Make ``ob`` a cloth collider: 2 mm outer thickness, friction 5."""
    ob.modifiers.new("Collision", "COLLISION")
    ob.collision.thickness_outer = 0.002
    ob.collision.cloth_friction = 5.0


def _cloth_object(bpy, g, arm, names, settings: dict, n_frames: int):
    """Garment ``g`` (a :class:`cloth.Garment`) as a skinned mesh under ``arm`` with a Cloth
    modifier of ``settings`` (:func:`cloth.cloth_settings`), pinned by its ``pin`` weights, cached
    over frames 1..n_frames."""
    ob = _link_mesh(bpy, g.name, g.vertices, g.faces, arm, g.weights, names)
    pin = ob.vertex_groups.new(name="pin")
    for i in np.flatnonzero(g.pin > 1e-3):
        pin.add([int(i)], float(g.pin[i]), "REPLACE")
    cm = ob.modifiers.new("Cloth", "CLOTH")
    s = cm.settings
    for key in ("quality", "mass", "air_damping", "tension_stiffness", "compression_stiffness",
                "shear_stiffness", "bending_stiffness", "tension_damping", "compression_damping",
                "shear_damping", "bending_damping", "pin_stiffness"):
        setattr(s, key, settings[key])
    s.vertex_group_mass = "pin"
    c = cm.collision_settings
    c.use_self_collision = False
    c.distance_min = settings["distance_min"]
    c.collision_quality = settings["collision_quality"]
    cm.point_cache.frame_start, cm.point_cache.frame_end = 1, n_frames
    return ob


def _evaluated_cloth(bpy, objs, root) -> list:
    """Per (cloth object, garment) of ``objs``, the simulated cloth of the current frame:
    (vertices (n, 3) float64 metres, less the root translation ``root`` (3,), faces, parts)."""
    dg = bpy.context.evaluated_depsgraph_get()
    cloth = []
    for ob, g in objs:
        ev = ob.evaluated_get(dg)
        me = ev.to_mesh()
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        ev.to_mesh_clear()
        cloth.append((co.reshape(-1, 3).astype(np.float64) - root, g.faces, g.part))
    return cloth


class SimulatedSource(DataSource):
    """The simulation behind the data-source interface (:class:`capenet.data.synthetic.DataSource`):
    ``sequences(split, n_sequences, frames)`` yields :class:`layout.Sequence` objects (simulated
    into ``out_dir``'s sequence files where they are missing, read back where they exist), their
    displacements :func:`cleaned` as :func:`pack` writes them (:func:`cleaned_sequence`, whose cache they share)."""

    name = "blender-cloth-simulation"

    def __init__(self, body: Body, out_dir: str, seed: int = 0, body_path: str = DEFAULT_BODY):
        self.body, self.out_dir, self.seed, self.body_path = body, out_dir, int(seed), body_path

    def sequences(self, split: str, n_sequences: int, frames: int = DEFAULTS["train"][1]):
        from .layout import Sequence

        plans = [p for p in plan(self.seed, {split: (n_sequences, frames)})]
        simulate(self.out_dir, plans, self.body_path, log=lambda s: None)
        for p in plans:
            d = read_sequence(sequence_path(self.out_dir, p))
            yield Sequence(p.name, d["pose"], d["rot"], cleaned_sequence(self.out_dir, p, self.body)[0], p.outfit,
                           d["info"], d["trans"])

    def meta(self) -> dict:
        return {"source": self.name, "generator_version": SIM_VERSION, "seed": self.seed}


def check_sequence(info: dict) -> str | None:
    """Why a simulated sequence is unusable (exploded, slipped off, holes), or None."""
    if info["max_disp_m"] > 0.15:
        return f"cloth exploded (displacement {info['max_disp_m'] * 1000:.0f} mm)"
    if info["hits_min"] < 0.7 * info["expected_covered"]:
        return f"garment slipped off ({info['hits_min']} of {info['expected_covered']} covered vertices reached)"
    if info["holes_max"] > 0.25 * info["expected_covered"]:
        return f"cloth passed through the body ({info['holes_max']} covered vertices without cloth along the normal)"
    return None


def read_sequence(path: str) -> dict:
    d = load_npz(path)
    d["info"] = json.loads(str(d["info"][0]))
    return d


def _sequence_info(path: str) -> dict:
    """A sequence file's info alone (npz members load lazily: the arrays are not read)."""
    with np.load(path, allow_pickle=False) as d:
        return json.loads(str(d["info"][0]))


def simulate(out_dir: str, plans: list[Plan], body_path: str = DEFAULT_BODY, log=print) -> int:
    """Simulate the plans whose sequence file is missing or stale (resumable); returns the count."""
    todo = [p for p in plans if not _is_current(out_dir, p)]
    if not todo:
        return 0
    body = Body.load(body_path)
    sim = Simulator(body)
    for p in todo:
        path = sequence_path(out_dir, p)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        arrays, info = sim.run(p, log=log)
        save_npz(path, dict(arrays, info=np.array([json.dumps(info, sort_keys=True)])))
        log(f"DONE {p.name} {info['total_s']}")
    return len(todo)


def _is_current(out_dir: str, p: Plan) -> bool:
    path = sequence_path(out_dir, p)
    if not os.path.isfile(path):
        return False
    try:
        return _sequence_info(path)["plan_key"] == p.key()
    except Exception:
        return False


def run_parallel(out_dir: str, plans: list[Plan], jobs: int, body_path: str, log=print) -> None:
    """Simulate in ``jobs`` worker processes (chunk k of jobs: plans k − 1, k − 1 + jobs, ...),
    relaying their progress with a time estimate."""
    todo = [p for p in plans if not _is_current(out_dir, p)]
    total = len(plans)
    done0 = total - len(todo)
    log(f"simdata: {total} sequences, {done0} already simulated, {len(todo)} to go, {jobs} worker(s)")
    if not todo:
        return
    procs = []
    for i in range(jobs):
        cmd = [sys.executable, "-u", "-m", "capenet.data.simulated", "--out", out_dir, "--chunk", f"{i + 1}/{jobs}",
               "--body", body_path, "--no-pack", "--plan-json", json.dumps(_counts_of(plans)), "--seed", str(plans[0].seed)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                      env=dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))))
    t0 = time.time()
    done = 0
    import selectors

    sel = selectors.DefaultSelector()
    for i, pr in enumerate(procs):
        sel.register(pr.stdout, selectors.EVENT_READ, i)
    open_ = len(procs)
    while open_:
        for key, _ in sel.select():
            line = key.fileobj.readline()
            if not line:
                sel.unregister(key.fileobj)
                open_ -= 1
                continue
            line = line.rstrip()
            if line.startswith("DONE "):
                done += 1
                el = time.time() - t0
                eta = el / done * (len(todo) - done)
                log(f"  {done0 + done}/{total} sequences ({line.split()[1]}), {el / 60:.1f} min, eta {eta / 60:.0f} min")
            elif line and not line.startswith(("Warp", "   ", "Module")):
                log(f"  [w{key.data}] {line}")
    bad = [i for i, pr in enumerate(procs) if pr.wait() != 0]
    if bad:
        raise SystemExit(f"simdata: worker(s) {bad} failed (see the lines above); rerun to resume")


def _counts_of(plans: list[Plan]) -> dict:
    """The ``counts`` of :func:`plan` that gave ``plans``."""
    out: dict = {}
    for p in plans:
        n, f, r, q = out.get(p.phase, (0, p.frames, 0, 0))
        out[p.phase] = (n + (p.base is None), f, r + (p.base is not None and not p.repeat), q + p.repeat)
    return {ph: c if c[3] else c[:3] if c[2] else c[:2] for ph, c in out.items()}


# ================================================================================ packing
JUMP_M = 0.005  # a vertex whose displacement changes by more than this between neighbouring frames jumped


def despike(disp: np.ndarray) -> np.ndarray:
    """(T, V, 3) displacements with single-frame collision spikes removed: each inner frame's
    value is the median of itself and its two neighbours, per vertex and coordinate. A value
    that moves steadily (a swinging hem) is unchanged; a frame that jumps out and back (the
    solver's collision jitter) takes its neighbours' value; a turning point is flattened by at
    most one frame's change. The first and last frames are kept."""
    d = np.asarray(disp)
    if len(d) < 3:
        return d.copy()
    out = d.copy()
    out[1:-1] = np.median(np.stack([d[:-2], d[1:-1], d[2:]]), axis=0)
    return out


#: steps at most per sequence of :func:`unfold`; each lowers the offsets on a folded face by this
#: fraction of their height above :data:`CLEARANCE`
UNFOLD_STEPS, UNFOLD_RATE = 30, 0.4


def _posed_offsets(body: Body, disp: np.ndarray, rot: np.ndarray):
    """The posed body (T, V, 3) and each displacement posed as a vector (T, V, 3), metres."""
    A = blend_transforms(body.weights, forward_kinematics(body.joints, body.parents, np.asarray(rot, np.float64)))
    P0 = np.einsum("tvij,vj->tvi", A[..., :3], body.vertices) + A[..., 3]
    return P0, np.einsum("tvij,tvj->tvi", A[..., :3], np.asarray(disp, np.float64))


def _face_normals(faces: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(T, F, 3) unnormalised face normals of (T, V, 3) vertices."""
    return np.cross(P[:, faces[:, 1]] - P[:, faces[:, 0]], P[:, faces[:, 2]] - P[:, faces[:, 0]])


def _folds(faces: np.ndarray, P0: np.ndarray, off: np.ndarray, counted: np.ndarray) -> np.ndarray:
    """(T, len(faces)) bool: the counted faces (T, len(faces)) whose posed clothed face
    (P0 + off, (T, V, 3)) points against the posed body face (P0) under it."""
    return ((_face_normals(faces, P0) * _face_normals(faces, P0 + off)).sum(-1) < 0) & counted


def folded_faces(body: Body, disp: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a clothed surface folds over itself.

    Args:
        body: the body the displacements belong to.
        disp: (T, V, 3) rest-pose displacements, metres.
        rot: (T, 24, 3, 3) local rotations, body frame.
    Returns:
        ((T, F) bool: the posed clothed face points against the posed body face under it;
        (T, F) bool: all three of the face's vertices are displaced, the faces counted).
    """
    P0, off = _posed_offsets(body, disp, rot)
    covered = (np.abs(np.asarray(disp)) > 0).any(-1)[:, body.faces].all(-1)
    return _folds(body.faces, P0, off, covered), covered


def unfold(body: Body, disp: np.ndarray, rot: np.ndarray, steps: int = UNFOLD_STEPS) -> tuple[np.ndarray, dict]:
    """(T, V, 3) displacements whose clothed surface does not fold over itself in the body's
    creases (armpits, crotch, the buttocks' cleft).

    The mapping (:class:`BodyMapper`) moves each vertex along its own posed normal to the cloth.
    In a crease those normals cross: the ray from the bottom of the crease meets the cloth that
    bridges it far out, the rays from the crease's sides meet it close in, and the surface through
    those points folds over (a blade that sticks out of the armpit when the arm comes down); where
    the crease is tighter than the offset, even equal offsets fold. A body offset cannot hold a
    bridge, so the cloth goes into the crease: each step finds the faces that fold over
    (:func:`folded_faces`) and lowers the offsets of their vertices a fraction
    (:data:`UNFOLD_RATE`) of the way down to :data:`CLEARANCE`, until none folds. Directions are
    kept and offsets only go down, never below the clearance; vertices of faces that never fold
    are not touched. A face that folds even at the clearance (the posed body's own crease is
    sharper than that) is left.

    Args:
        body: the body the displacements belong to.
        disp: (T, V, 3) rest-pose displacements, metres (0 where there is no cloth).
        rot: (T, 24, 3, 3) local rotations, body frame.
    Returns:
        (displacements (T, V, 3) metres, {"folded": faces folded before, "left": after,
        "counted": displaced faces, "changed": vertex-frames lowered, "change_m": their mean
        lowering}).
    """
    d = np.asarray(disp, np.float64)
    F = body.faces
    h = np.linalg.norm(d, axis=-1)  # (T, V) the offsets
    covered_v = h > 0
    u = np.divide(d, h[..., None], out=np.zeros_like(d), where=covered_v[..., None])
    P0, w = _posed_offsets(body, u, rot)  # w (T, V, 3): each offset's posed unit direction
    covered = covered_v[:, F].all(-1)
    h0 = h.copy()

    def folds(faces):
        """(T, len(faces)) bool: which of ``faces`` fold over at the offsets h."""
        return _folds(F[faces], P0, h[..., None] * w, covered[:, faces])

    flip = folds(np.arange(len(F)))
    folded = int(flip.sum())
    # only the vertices of folded faces move, so only the faces that touch them can change
    moving = np.zeros(body.n_vertices, bool)
    moving[F[flip.any(0)]] = True
    active = np.flatnonzero(moving[F].any(1))
    flip = flip[:, active]
    for _ in range(steps):
        t, f = np.nonzero(flip)
        if not len(t):
            break
        sel = np.zeros(h.shape, bool)
        sel[t[:, None], F[active[f]]] = True
        h = np.where(sel, h - UNFOLD_RATE * (h - np.minimum(h, CLEARANCE)), h)
        flip = folds(active)
    left = int(flip.sum())
    changed = h < h0
    stats = {"folded": int(folded), "left": int(left), "counted": int(covered.sum()),
             "changed": int(changed.sum()), "change_m": float((h0 - h)[changed].mean()) if changed.any() else 0.0}
    return np.where(changed[..., None], u * h[..., None], d).astype(np.asarray(disp).dtype), stats


#: offsets over MEDIAL_MIN are checked by :func:`clip_medial`: the cloth point must lie no nearer
#: than MEDIAL_RATIO times its offset to the posed body, found by MEDIAL_STEPS bisection steps
MEDIAL_MIN, MEDIAL_RATIO, MEDIAL_STEPS = 0.01, 0.7, 8


def clip_medial(body: Body, disp: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, dict]:
    """(T, V, 3) displacements cut where the mapping's ray left the body's gap (the closed
    armpit: the ray from the armpit runs down between arm and torso, or through the arm, and meets
    the sleeve on the arm's far side, 9-10 cm out, which a model decodes as a fin).

    Cloth that belongs to a vertex lies nearer that vertex than any other part of the body; an
    offset whose cloth point is nearer another part of the posed body than ``MEDIAL_RATIO`` times
    the offset has crossed the middle of the gap. Each offset over :data:`MEDIAL_MIN` is checked
    against the posed body's nearest point (mathutils' BVH tree), and one that fails is bisected
    (:data:`MEDIAL_STEPS` steps) to the longest that passes. Directions are kept, offsets only go
    down and never below :data:`CLEARANCE`. Cutting at the first body hit on the segment instead
    leaves about 6 cm in the armpit (the ray runs down the gap; docs/evaluation.md, History 15).

    Args:
        body: the body the displacements belong to.
        disp: (T, V, 3) rest-pose displacements, metres (0 where there is no cloth).
        rot: (T, 24, 3, 3) local rotations, body frame.
    Returns:
        (displacements (T, V, 3) metres, {"checked": offsets over MEDIAL_MIN, "cut": offsets cut,
        "cut_m": their mean cut}).
    """
    import bpy  # noqa: F401  (mathutils comes with bpy)
    from mathutils.bvhtree import BVHTree

    d = np.asarray(disp, np.float64)
    h = np.linalg.norm(d, axis=-1)  # (T, V)
    P0, off = _posed_offsets(body, d, rot)
    faces = body.faces.tolist()
    scale = np.ones(h.shape)
    checked = 0
    for t in range(len(d)):
        cand = np.flatnonzero(h[t] > MEDIAL_MIN)
        checked += len(cand)
        if not len(cand):
            continue
        tree = BVHTree.FromPolygons(P0[t].tolist(), faces, all_triangles=True)

        def passes(v, s):
            """the cloth point at s times vertex v's offset is far enough from the posed body"""
            return tree.find_nearest((P0[t, v] + s * off[t, v]).tolist())[3] >= MEDIAL_RATIO * s * h[t, v]

        for v in cand:
            if passes(v, 1.0):
                continue
            lo, hi = 0.0, 1.0
            for _ in range(MEDIAL_STEPS):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if passes(v, mid) else (lo, mid)
            scale[t, v] = max(lo, CLEARANCE / h[t, v])
    cut = scale < 1.0
    stats = {"checked": int(checked), "cut": int(cut.sum()),
             "cut_m": float(((1.0 - scale) * h)[cut].mean()) if cut.any() else 0.0}
    return np.where(cut[..., None], d * scale[..., None], d).astype(np.asarray(disp).dtype), stats


def jumps(disp: np.ndarray, threshold: float = JUMP_M) -> tuple[int, int]:
    """(vertex-frames whose displacement changes by more than ``threshold`` metres since the
    previous frame, vertex-frames counted), over the vertices the sequence moves at all."""
    d = np.asarray(disp)
    mask = (np.abs(d) > 0).any(axis=(0, 2))
    if len(d) < 2 or not mask.any():
        return 0, 0
    step = np.linalg.norm(np.diff(d[:, mask], axis=0), axis=-1)
    return int((step > threshold).sum()), int(step.size)


#: frames of one sequence "in nearly the same pose": pose features within this (Euclidean), and
#: at least this many frames apart
SAME_POSE_TOL, SAME_POSE_GAP = 0.25, 6


def same_pose_pairs(f: np.ndarray, tol: float = SAME_POSE_TOL, min_gap: int = SAME_POSE_GAP):
    """(i, j) frame indices of the ordered pairs of a sequence (pose features (T, 126)) at least
    ``min_gap`` apart whose features differ by less than ``tol``."""
    D = np.linalg.norm(f[:, None] - f[None], axis=-1)
    return np.nonzero((D < tol) & (np.abs(np.arange(len(f))[:, None] - np.arange(len(f))[None]) >= min_gap))


def quasi_static(disp: np.ndarray, rot: np.ndarray, tol: float = SAME_POSE_TOL, min_gap: int = SAME_POSE_GAP) -> dict | None:
    """How much of a sequence no pose-only model can explain: over pairs of frames at least
    ``min_gap`` apart whose 126-d pose features differ by less than ``tol`` (Euclidean), the mean
    displacement difference per garment vertex (m), against the rigid baseline (the middle
    frame reused on every frame). None where the sequence revisits no pose."""
    f = pose_features(np.asarray(rot, np.float64).reshape(len(rot), 24, 3, 3))
    i, j = same_pose_pairs(f, tol, min_gap)
    mask = (np.abs(disp) > 0).any(axis=(0, 2))
    if not len(i) or not mask.any():
        return None
    d = np.asarray(disp[:, mask], np.float64)
    same = np.linalg.norm(d[i] - d[j], axis=-1).mean()
    rigid = np.linalg.norm(d - d[len(d) // 2][None], axis=-1).mean()
    return {"same_pose_m": float(same), "rigid_m": float(rigid), "pairs": int(len(i) // 2)}


def cleaned(body: Body, seq: dict) -> tuple[np.ndarray, dict]:
    """A simulated sequence's displacements as packed: :func:`despike`, :func:`clip_medial`, then
    :func:`unfold`; (T, V, 3) metres and their counts ({"unfold": ..., "medial": ...})."""
    medial, ms = clip_medial(body, despike(seq["disp"]), seq["rot"])
    out, us = unfold(body, medial, seq["rot"])
    return out, {"unfold": us, "medial": ms}


#: what :func:`cleaned` does, in the key of pack's cache of cleaned sequences (change it with the rules)
CLEAN_RULES = f"despike3;medial{MEDIAL_MIN},{MEDIAL_RATIO},{MEDIAL_STEPS};unfold{UNFOLD_STEPS},{UNFOLD_RATE};clear{CLEARANCE}"


def _cleaned_path(out_dir: str, p: Plan) -> str:
    return os.path.join(out_dir, "cleaned", os.path.basename(sequence_path(out_dir, p)))


def _clean_key(out_dir: str, p: Plan) -> dict:
    """What a cached cleaned sequence was made from: the plan, the rules, the sequence file."""
    st = os.stat(sequence_path(out_dir, p))
    return {"plan_key": p.key(), "rules": CLEAN_RULES, "source": [st.st_size, st.st_mtime_ns]}


def _read_cleaned(out_dir: str, p: Plan, with_disp: bool = True) -> tuple[np.ndarray | None, dict] | None:
    """A sequence's cleaned displacements (T, V, 3) metres (None unless ``with_disp``: only the
    key is read then) and counts from pack's cache, or None where it is missing or was made from
    another simulation or by other rules."""
    path = _cleaned_path(out_dir, p)
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as d:
            info = json.loads(str(d["info"][0]))
            if any(info.get(k) != v for k, v in _clean_key(out_dir, p).items()):
                return None
            return (d["disp"] if with_disp else None), info["stats"]
    except Exception:
        return None


def cleaned_sequence(out_dir: str, p: Plan, body: Body) -> tuple[np.ndarray, dict]:
    """A simulated sequence's :func:`cleaned` displacements (T, V, 3) float32 metres and counts,
    read from the cache in ``<out>/cleaned/`` or, where that is missing or stale, cleaned and
    written there (a temporary name, then renamed)."""
    hit = _read_cleaned(out_dir, p)
    if hit is not None:
        return hit
    disp, stats = cleaned(body, read_sequence(sequence_path(out_dir, p)))
    disp = disp.astype(np.float32)
    path = _cleaned_path(out_dir, p)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.npz"
    save_npz(tmp, {"disp": disp, "info": np.array([json.dumps({**_clean_key(out_dir, p), "stats": stats}, sort_keys=True)])})
    os.replace(tmp, path)
    return disp, stats


def _clean_one(args) -> str:
    """Worker of :func:`clean_all`: one sequence cleaned into its cache file; returns its name."""
    out_dir, p, body_path = args
    cleaned_sequence(out_dir, p, Body.load(body_path))
    return p.name


def clean_all(out_dir: str, plans: list[Plan], body_path: str = DEFAULT_BODY, jobs: int = 2, log=print) -> None:
    """:func:`cleaned` once per sequence, in ``jobs`` worker processes, into ``<out>/cleaned/``
    (resumable: a rerun cleans only what is missing or stale), so that pack's statistics and its
    streaming read one result."""
    todo = [p for p in plans if _read_cleaned(out_dir, p, with_disp=False) is None]
    if not todo:
        return
    log(f"cleaning {len(todo)} sequence(s) in {jobs} worker(s)")
    t0 = time.time()
    work = [(out_dir, p, body_path) for p in todo]
    if jobs <= 1:
        results = map(_clean_one, work)
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(jobs)
        results = pool.imap_unordered(_clean_one, work)
    try:
        for k, name in enumerate(results, 1):
            if k % 16 == 0 or k == len(todo):
                log(f"  cleaned {k}/{len(todo)}, {(time.time() - t0) / 60:.1f} min")
    finally:
        if jobs > 1:
            pool.close()
            pool.join()


def pack(out_dir: str, plans: list[Plan], body_path: str = DEFAULT_BODY, log=print, jobs: int = 2) -> dict:
    """Write the packed layout from the sequence files (deterministic: same files, same dataset);
    the sequences are :func:`cleaned` first, in ``jobs`` processes (:func:`clean_all`)."""
    body = Body.load(body_path)
    missing = [p.name for p in plans if not _is_current(out_dir, p)]
    if missing:
        raise SystemExit(f"simdata: {len(missing)} sequence(s) not simulated yet (e.g. {missing[0]}): run without --pack first")
    kept, rejected = [], []
    for p in plans:
        why = check_sequence(_sequence_info(sequence_path(out_dir, p)))
        if why:
            rejected.append({"name": p.name, "why": why})
            log(f"  left out {p.name}: {why}")
        else:
            kept.append(p)
    clean_all(out_dir, kept, body_path, jobs, log)
    phases: dict[str, list] = {}
    qs, jit, unf, med = {}, {}, {}, {}
    for p in kept:
        path = sequence_path(out_dir, p)
        d = read_sequence(path)
        info = d["info"]
        if not p.repeat:  # the dataset's own statistics; a repeat is a measuring device of make eval's
            clean, st = cleaned_sequence(out_dir, p, body)
            fs, ms = st["unfold"], st["medial"]
            j = jit.setdefault(p.phase, np.zeros(3, np.int64))
            j += (*jumps(d["disp"])[:1], *jumps(clean))
            u = unf.setdefault(p.phase, np.zeros(5))
            u += (fs["folded"], fs["left"], fs["counted"], fs["changed"], fs["changed"] * fs["change_m"])
            m = med.setdefault(p.phase, np.zeros(3))
            m += (ms["checked"], ms["cut"], ms["cut"] * ms["cut_m"])
            q = quasi_static(clean, d["rot"])
            if q:
                qs.setdefault(p.phase, []).append(q)
        n = len(d["pose"])
        of = None if p.base is None else next(b.name for b in plans if b.phase == p.phase and b.k == p.base and b.base is None)
        replay_of, repeat_of = (None, of) if p.repeat else (of, None)
        phases.setdefault(p.phase, []).append(SequenceSource(
            p.name, n, p.outfit,
            (lambda path=path, p=p: iter([(lambda d: (d["pose"], d["rot"], cleaned_sequence(out_dir, p, body)[0], d["trans"]))(
                load_npz(path))])),
            {**{k: info[k] for k in ("motion", "motion_params", "style", "cloth", "phase", "index", "max_disp_m",
                                     "holes_max", "sim_s", "map_s")}, "speed": p.speed, "replay_of": replay_of,
               "repeat_of": repeat_of}))
    order = [ph for ph in ("train", "val", "test") if ph in phases]
    quasi = {}
    for ph, rows in qs.items():
        same = float(np.mean([r["same_pose_m"] for r in rows]))
        rigid = float(np.mean([r["rigid_m"] for r in rows]))
        quasi[ph] = {"sequences": len(rows), "same_pose_mm": same * 1e3, "rigid_mm": rigid * 1e3,
                     "unexplained_fraction": same / rigid if rigid else None}
    jitter = {ph: {"jump_mm": JUMP_M * 1e3, "raw_fraction": float(j[0] / max(j[2], 1)),
                   "despiked_fraction": float(j[1] / max(j[2], 1))} for ph, j in jit.items()}
    unfolded = {ph: {"folded_fraction": float(u[0] / max(u[2], 1)), "left_fraction": float(u[1] / max(u[2], 1)),
                     "lowered_vertex_frames": int(u[3]), "mean_lowering_mm": float(1e3 * u[4] / max(u[3], 1))}
                for ph, u in unf.items()}
    medial = {ph: {"checked_offsets": int(m[0]), "cut_offsets": int(m[1]), "mean_cut_mm": float(1e3 * m[2] / max(m[1], 1))}
              for ph, m in med.items()}
    counts = {ph: {"sequences": len(phases[ph]), "frames": int(sum(s.n_frames for s in phases[ph])),
                   "per_outfit": [int(sum(s.n_frames for s in phases[ph] if s.outfit == o)) for o in range(4)]}
              for ph in order}
    meta = {**SimulatedSource(body, out_dir, plans[0].seed).meta(),
            "vertex_count": body.n_vertices, "topology_hash": body.topology_hash, "outfits": list(OUTFITS),
            "fps": FPS, "body": "body.npz", "counts": counts, "rejected": rejected, "quasi_static": quasi,
            "jitter": jitter, "despike": "median of 3 neighbouring frames per vertex and coordinate (despike)",
            "unfold": {"rule": "offsets on faces that fold over lowered towards the clearance (unfold)", **unfolded},
            "medial": {"rule": (f"offsets over {MEDIAL_MIN * 100:g} cm cut until the cloth point lies no nearer than "
                                f"{MEDIAL_RATIO:g} times the offset to the posed body (clip_medial), before unfold"), **medial},
            "recorded_from_frame": FIRST_RECORDED,
            "settle_frames": SETTLE, "transition_frames": TRANSITION, "dropped_frames_at_end": DROP,
            "split_rule": (f"test: motion types {list(TEST_MOTIONS)} (never in train or val), parameters inside the "
                           f"held-out band {list(M.HELD_OUT)}; val: held-out sequences (own motion and style streams) "
                           f"of the training motion types {list(TRAIN_MOTIONS)}"),
            "simulator": {"solver": "Blender cloth (bpy)", "proxy_vertices": PROXY_VERTICES, "clearance_m": CLEARANCE}}
    shutil.copyfile(body_path, os.path.join(out_dir, "body.npz"))
    meta = write_dataset(out_dir, {ph: phases[ph] for ph in order}, meta, vertex_count=body.n_vertices, log=None)
    log(f"packed {out_dir}: " + ", ".join(f"{ph} {c['frames']} frames / {c['sequences']} sequences" for ph, c in counts.items())
        + (f"; {len(rejected)} left out" if rejected else ""))
    for ph, q in jitter.items():
        log(f"  jitter ({ph}): {100 * q['raw_fraction']:.1f} % of vertex-frames jump by more than 5 mm, "
            f"{100 * q['despiked_fraction']:.1f} % after despiking")
    for ph, q in medial.items():
        log(f"  medial ({ph}): {q['cut_offsets']} of {q['checked_offsets']} offsets over {MEDIAL_MIN * 100:g} cm cut, "
            f"by {q['mean_cut_mm']:.1f} mm on average")
    for ph, q in unfolded.items():
        log(f"  unfold ({ph}): {100 * q['folded_fraction']:.2f} % of the clothed faces folded over, "
            f"{100 * q['left_fraction']:.3f} % after lowering {q['lowered_vertex_frames']} vertex-frames "
            f"by {q['mean_lowering_mm']:.1f} mm on average")
    for ph, q in quasi.items():
        log(f"  quasi-static ({ph}): frames of nearly the same pose differ by {q['same_pose_mm']:.2f} mm per garment "
            f"vertex, the rigid baseline by {q['rigid_mm']:.2f} mm ({100 * q['unexplained_fraction']:.0f} % unexplained by the pose)")
    return meta


# ================================================================================ grid picture
def render_grid(out_dir: str, png: str, plans: list[Plan], body_path: str = DEFAULT_BODY, columns: int = 6) -> None:
    """Simulated garments as the network learns them (displacements posed with the body's
    skinning): one outfit type per row, ``columns`` sequences of different motions, each at
    the frame farthest from the rest pose; top blue, bottom grey (by the rest coverage)."""
    from ..pictures import garment_colours, posed, render_coloured

    body = Body.load(body_path)
    base = ClothBase(body)
    meshes, colours, labels = [], [], []
    for outfit in range(4):
        seen: set[str] = set()
        for p in plans:
            if p.outfit != outfit or p.generator in seen or not _is_current(out_dir, p) or len(seen) >= columns:
                continue
            seen.add(p.generator)
            d = read_sequence(sequence_path(out_dir, p))
            f = int(np.argmax(np.linalg.norm(pose_features(d["rot"].astype(np.float64)) - pose_features(
                np.tile(np.eye(3), (1, 24, 1, 1))), axis=1)))
            cu, cl = base.coverage(p.style())
            disp = cleaned_sequence(out_dir, p, body)[0][f]  # as packed: what the model learns
            meshes.append((posed(body, disp, d["rot"][f]), body.faces))
            colours.append(garment_colours(disp, bottom=cl > cu))
            labels.append(f"{OUTFITS[outfit]} · {p.generator} · {p.phase}")
    render_coloured(meshes, colours, labels, png, rows=4, size=(columns * 380, 4 * 640))


# ================================================================================ CLI
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m capenet.data.simulated", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="dataset folder (sequence files go to <out>/sequences)")
    ap.add_argument("--grid", help="only render a picture of the simulated sequences in --out to this PNG")
    ap.add_argument("--body", default=DEFAULT_BODY)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--chunk", help="k/n: simulate only chunk k of n, k = 1..n (plans k - 1, k - 1 + n, ...), then stop")
    ap.add_argument("--pack", action="store_true", help="only pack the simulated sequences")
    ap.add_argument("--no-pack", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--plan-json", help=argparse.SUPPRESS)
    ap.add_argument("--sequences", help="phase=N,... sequences per phase (default "
                    + ",".join(f"{k}={v[0]}" for k, v in DEFAULTS.items()) + ")")
    ap.add_argument("--frames", help="phase=N,... motion frames per sequence (default "
                    + ",".join(f"{k}={v[1]}" for k, v in DEFAULTS.items()) + ")")
    ap.add_argument("--replays", help="phase=N,... speed replays per phase (default "
                    + ",".join(f"{k}={v[2] if len(v) > 2 else 0}" for k, v in DEFAULTS.items()) + ")")
    ap.add_argument("--repeats", help="phase=N,... repeats per phase (each sequence j < N simulated again with "
                    "the cloth 0.1 %% heavier; default " + ",".join(f"{k}={v[3] if len(v) > 3 else 0}" for k, v in DEFAULTS.items()) + ")")
    a = ap.parse_args(argv)
    counts = {k: tuple(v) for k, v in json.loads(a.plan_json).items()} if a.plan_json else dict(DEFAULTS)
    for opt, slot in ((a.sequences, 0), (a.frames, 1), (a.replays, 2), (a.repeats, 3)):
        for item in (opt.split(",") if opt else []):
            ph, _, v = item.partition("=")
            if ph not in counts or not v.isdigit():
                ap.error(f"bad phase count {item!r} (phases: {', '.join(counts)})")
            c = list(counts[ph]) + [0] * (4 - len(counts[ph]))
            c[slot] = int(v)
            counts[ph] = tuple(c)
    try:
        plans = plan(a.seed, counts)
    except ValueError as exc:  # more replays or repeats than sequences
        ap.error(str(exc))
    if a.grid:
        render_grid(a.out, a.grid, plans, a.body)
        print(f"wrote {a.grid}")
        return 0
    if a.chunk:
        try:
            k, n = (int(x) for x in a.chunk.split("/"))
        except ValueError:
            ap.error(f"--chunk must be k/n, got {a.chunk!r}")
        if not 1 <= k <= n:
            ap.error(f"--chunk {a.chunk}: k must be from 1 to {n}")
        simulate(a.out, plans[k - 1::n], a.body)
        return 0
    if not a.pack:
        run_parallel(a.out, plans, a.jobs, a.body)
    if not a.no_pack:
        pack(a.out, plans, a.body, jobs=a.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
