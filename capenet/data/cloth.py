"""Garment meshes for Blender's cloth solver, cut from the open body (numpy only, no bpy).

A garment is a piece of the body's surface, coarsened, cut along a smooth hem line and pushed
out by its ease: every cloth vertex comes from a point of the body, so it carries that point's
skinning weights (the Armature modifier before the Cloth modifier moves the pinned band with the
body) and its body part (the ray mapping of :mod:`capenet.data.simulated` only accepts a hit on
cloth of the body vertex's own part, so a torso vertex never takes the sleeve hanging beside it).

Outlines come from the procedural garment model (:mod:`capenet.data.garments`): its rest-pose
coverage of the upper and lower garment is a smooth field on the body whose 0.5 level is the
hem, neckline, cuff and waistband of a style (sleeve and leg length, hem and waist height, the
outfit's neckline). The top is cut at ``coverage_top = 0.5``, the bottom at
``coverage_bottom = 0.5``, on the body coarsened by quadric decimation to about
:data:`BASE_VERTICES` vertices (cloth cost grows with the vertex count; 2–3 cm edges).

Units: metres, body frame (Z up, facing −Y), the body's rest (T-) pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cape_addon.core.body import Body
from cape_addon.core.geometry import mesh_edges, vertex_normals

from . import garments as G

#: vertex count of the coarsened body the garments are cut from
BASE_VERTICES = 4000
#: body parts (joint names) for the ray mapping: a hit counts only on cloth of a part in which
#: the body vertex has at least :data:`PART_MIN_WEIGHT` of its skinning weight
PARTS = {
    "torso": ("Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "L_Collar", "R_Collar", "Head"),
    "arm_L": ("L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand"),
    "arm_R": ("R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand"),
    "leg_L": ("L_Hip", "L_Knee", "L_Ankle", "L_Foot"),
    "leg_R": ("R_Hip", "R_Knee", "R_Ankle", "R_Foot"),
}
PART_MIN_WEIGHT = 0.05
#: a snap moves a vertex onto the hem line when the crossing lies this close to it (fraction of
#: the edge), so the cut makes no sliver triangles
SNAP = 0.3
#: goal weight of the cuff of long sleeves and trousers (1: the cuff follows the wrist or ankle; the
#: solver does not keep a fast-bending forearm or shin inside a free sleeve or trouser leg)
CUFF_PIN = 1.0


@dataclass
class ClothStyle:
    """The sampled style of one outfit instance: the procedural style (outline: hem, sleeve and
    leg length, waist; :class:`garments.GarmentStyle`) plus the cloth's own unit parameters."""

    outline: G.GarmentStyle
    loose_top: float  # 0 fitted … 1 loose: ease of the top (8–38 mm on the torso)
    loose_bottom: float  # same for the bottom (5–25 mm on the legs)
    thickness: float  # 0 thin and soft (jersey) … 1 thick and stiff (denim): mass, stiffness, collision distance

    @property
    def outfit(self) -> int:
        return self.outline.outfit

    def to_dict(self) -> dict:
        return {"outline": self.outline.to_dict(), "loose_top": round(self.loose_top, 6),
                "loose_bottom": round(self.loose_bottom, 6), "thickness": round(self.thickness, 6)}


def sample_cloth_style(rng: np.random.Generator, outfit: int) -> ClothStyle:
    """A style for outfit ``outfit`` (order of ``layout.OUTFITS``): the outline from
    :func:`garments.sample_style`, looseness from Beta(1.6, 1.8), thickness uniform."""
    outline = G.sample_style(rng, outfit)
    u = rng.random(1)
    return ClothStyle(outline, loose_top=float(rng.beta(1.6, 1.8)), loose_bottom=float(rng.beta(1.6, 1.8)),
                      thickness=float(u[0]))


def cloth_settings(style: ClothStyle) -> dict:
    """Blender cloth and collision settings from the style (SI units: kg per vertex, metres).

    Kept close to quasi-static (CAPE sees only the current pose): strong internal damping of
    stretch, shear and bending (oscillations of the cloth itself die out within a few frames)
    but little air drag (which would hold the cloth back in the world while the body moves);
    ten solver steps per frame."""
    t = style.thickness
    return {"quality": 10, "mass": 0.15 + 0.25 * t, "air_damping": 1.0,
            "tension_stiffness": 10.0 + 25.0 * t, "compression_stiffness": 10.0 + 25.0 * t,
            "shear_stiffness": 5.0 + 15.0 * t, "bending_stiffness": 0.05 + 2.0 * t * t,
            "tension_damping": 25.0, "compression_damping": 25.0, "shear_damping": 25.0, "bending_damping": 1.0,
            "distance_min": 0.002 + 0.002 * t, "collision_quality": 4, "pin_stiffness": 1.0}


@dataclass
class Garment:
    """One cloth mesh in the body's rest pose.

    vertices (n, 3) metres; faces (m, 3); weights (n, 24) skinning weights (rows sum to 1);
    pin (n,) goal weight in [0, 1] (1 = follows the skinned body); part (m,) index into
    :data:`PARTS` of each triangle; source (n, 3) body vertex indices and (n, 3) barycentric
    weights of the body point each cloth vertex was cut from.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    pin: np.ndarray
    part: np.ndarray
    src_index: np.ndarray
    src_weight: np.ndarray


class ClothBase:
    """The coarsened body every garment of one body is cut from, computed once per body."""

    def __init__(self, body: Body, n_vertices: int = BASE_VERTICES):
        from ..mesh import DECIMATION_CACHE, cached_decimation

        self.body = body
        self.keep, self.faces = cached_decimation(body.vertices, body.faces, n_vertices, DECIMATION_CACHE)
        self.model = G.GarmentModel(body)
        self.normals = body.normals.astype(np.float64)
        J = {n: i for i, n in enumerate(body.joint_names)}
        self.part_weights = np.stack([body.weights[:, [J[n] for n in names]].sum(1) for names in PARTS.values()], 1)

    def coverage(self, style: ClothStyle) -> tuple[np.ndarray, np.ndarray]:
        """(V,) rest-pose coverage of the top and of the bottom on every body vertex, in [0, 1]."""
        inst = self.model.instance(style.outline)
        _, cu, cl = inst.displacements(np.tile(np.eye(3), (1, 24, 1, 1)), return_coverage=True)
        return cu[0], cl[0]

    def garments(self, style: ClothStyle) -> tuple[Garment, Garment]:
        """(top, bottom) for a style."""
        cu, cl = self.coverage(style)
        g = self.model.geom
        inst_p = self.model.instance(style.outline).p
        body = self.body
        J = {n: i for i, n in enumerate(body.joint_names)}
        lt, lb = style.loose_top, style.loose_bottom
        V = body.vertices
        z = V[:, 2]
        # ease profiles over the body (metres): the top rests on the shoulders (a few mm there)
        # and hangs free below the chest; the bottom grips at the waistband
        z_sh, z_chest = g.z_shoulder, g.z_shoulder - 0.18
        torso_free = np.clip((z_sh - z) / (z_sh - z_chest), 0.0, 1.0)
        arm_w = self.part_weights[:, 1] + self.part_weights[:, 2]
        leg_w = self.part_weights[:, 3] + self.part_weights[:, 4]
        ease_top = (1 - arm_w) * (0.006 + (0.004 + 0.030 * lt) * torso_free) + arm_w * (0.008 + 0.020 * lt)
        waist = inst_p["waist"]
        below_waist = np.clip((waist - 0.02 - z) / 0.08, 0.0, 1.0)
        ease_bottom = 0.006 + (0.002 + 0.020 * lb) * np.maximum(below_waist, leg_w)
        # where the top overlaps the bottom it lies outside it
        ease_top = np.maximum(ease_top, np.where(cl > 0.0, ease_bottom + 0.008, 0.0))
        # long sleeves and trousers end in a cuff that holds them at the wrist and ankle (a soft pin
        # over the last 3 cm), so they keep their length instead of riding up the limb
        cuff_top = self._cuff(g.arm, g.a_arm, inst_p["sleeve_hem"]) if style.outline.long_sleeves else 0.0
        cuff_bottom = self._cuff(g.leg, g.a_leg, inst_p["leg_hem"]) if style.outline.long_legs else 0.0
        top = self._cut("top", cu - 0.5, ease_top, pin=np.maximum(self._pin_top(J), cuff_top))
        waistband = np.clip((z - (waist - 0.035)) / 0.02, 0.0, 1.0)
        bottom = self._cut("bottom", cl - 0.5, ease_bottom, pin=np.maximum(waistband, cuff_bottom))
        return top, bottom

    def _cuff(self, tubes: dict, member: dict, hem: float) -> np.ndarray:
        """(V,) soft pin (:data:`CUFF_PIN`) over the last 3 cm before a limb's hem."""
        g = self.model.geom
        out = np.zeros(self.body.n_vertices)
        for side in "LR":
            near = np.clip((tubes[side].s - (hem - 0.03)) / 0.01, 0.0, 1.0) * (member[side] > 0.5)
            out[g.idx] = np.maximum(out[g.idx], CUFF_PIN * near)
        return out

    def _pin_top(self, J) -> np.ndarray:
        """(V,) pin weight of the top: the collar and the tops of the shoulders (upward-facing
        skin within 13 cm of the neck), fading out over the last 4 cm."""
        V, N = self.body.vertices, self.normals
        neck = self.body.joints[J["Neck"]]
        d = np.hypot(V[:, 0] - neck[0], V[:, 1] - neck[1])
        up = np.clip((N[:, 2] - 0.35) / 0.3, 0.0, 1.0)
        high = np.clip((V[:, 2] - (self.model.geom.z_shoulder - 0.02)) / 0.03, 0.0, 1.0)
        return np.clip((0.13 - d) / 0.04, 0.0, 1.0) * up * high

    # ------------------------------------------------------------------ cutting
    def _project(self, P: np.ndarray):
        """Closest body points of points (n, 3): (body vertex indices (n, 3), barycentric (n, 3),
        positions (n, 3))."""
        from cape_addon.core.geometry import closest_points_on_mesh

        V, F = self.body.vertices, self.body.faces
        tri, bary, _ = closest_points_on_mesh(P, V, F)
        return F[tri], bary, np.einsum("vk,vkd->vd", bary, V[F[tri]])

    def _crossings(self, level: np.ndarray, pin: np.ndarray, pout: np.ndarray, iters: int = 10):
        """Where ``level`` (V,), sampled on the body, crosses 0 between points inside (n, 3) and
        outside (n, 3) it, by bisection along each segment (projected onto the body): the
        fraction t from the inside point, and the body point there (indices, barycentric, position)."""
        lo, hi = np.zeros(len(pin)), np.ones(len(pin))
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            idx, bary, _ = self._project(pin + mid[:, None] * (pout - pin))
            ins = np.einsum("vk,vk->v", bary, level[idx]) >= 0
            lo, hi = np.where(ins, mid, lo), np.where(ins, hi, mid)
        t = 0.5 * (lo + hi)
        return (t,) + self._project(pin + t[:, None] * (pout - pin))

    def _cut(self, name: str, level: np.ndarray, ease: np.ndarray, pin: np.ndarray) -> Garment:
        """The part of the coarsened body where ``level`` (V,) ≥ 0, cut along ``level = 0`` (the
        crossing on each coarse edge found on the body itself; vertices close to it snapped onto
        it, then the crossing triangles clipped), largest connected piece, pushed out along the
        body normals by ``ease``."""
        keep, F = self.keep, self.faces
        n = len(keep)
        f = level[keep].astype(np.float64).copy()
        # per coarse vertex, as barycentric sources on the body: (n, 3) indices and weights
        sidx = np.stack([keep, keep, keep], 1)
        sw = np.tile([1.0, 0.0, 0.0], (n, 1))
        pos = self.body.vertices[keep].copy()
        E = mesh_edges(F)

        def crossing_edges():
            ins = f >= 0
            c = E[ins[E[:, 0]] != ins[E[:, 1]]]
            first_in = ins[c[:, 0]]
            return np.where(first_in, c[:, 0], c[:, 1]), np.where(first_in, c[:, 1], c[:, 0])

        # 1. snap vertices lying close to the hem onto it
        i, o = crossing_edges()
        t, ci, cb, cp = self._crossings(level, pos[i], pos[o])
        moved_to = np.zeros((n, 3))
        moved_n = np.zeros(n)
        for near, tt in ((i, t), (o, 1 - t)):
            m = tt < SNAP
            np.add.at(moved_to, near[m], cp[m])
            np.add.at(moved_n, near[m], 1.0)
        snapped = moved_n > 0
        if snapped.any():
            sidx[snapped], sw[snapped], pos[snapped] = self._project(moved_to[snapped] / moved_n[snapped, None])
            f[snapped] = 0.0
        # 2. clip the triangles that still cross the level set
        i, o = crossing_edges()
        i, o = i[f[i] > 0], o[f[i] > 0]
        new = {}
        if len(i):
            _, ci, cb, cp = self._crossings(level, pos[i], pos[o])
            new = {(int(a), int(b)): n + k for k, (a, b) in enumerate(zip(i, o))}
            sidx, sw, pos = np.concatenate([sidx, ci]), np.concatenate([sw, cb]), np.concatenate([pos, cp])
        inside = f >= 0

        def crossing(a: int, b: int) -> int:  # a inside, b outside
            return a if f[a] == 0.0 else new[(a, b)]

        out_faces = []
        for tri in F[inside[F].any(1)]:
            ins = inside[tri]
            if ins.all():
                out_faces.append(tri)
                continue
            k = int(np.flatnonzero(~ins)[0]) if ins.sum() == 2 else int(np.flatnonzero(ins)[0])
            r = np.roll(tri, -k)  # the odd vertex first, orientation kept
            if ins.sum() == 2:  # r[0] outside: quad r1 r2 c(r2,r0) c(r1,r0)
                c2, c1 = crossing(r[2], r[0]), crossing(r[1], r[0])
                out_faces += [(r[1], r[2], c2), (r[1], c2, c1)]
            else:  # r[0] inside: triangle r0 c(r0,r1) c(r0,r2)
                out_faces.append((r[0], crossing(r[0], r[1]), crossing(r[0], r[2])))
        faces = np.array(out_faces, np.int64).reshape(-1, 3)
        faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
        # 3. the largest connected piece, vertices renumbered
        faces = _largest_component(faces, len(pos))
        used = np.unique(faces)
        remap = -np.ones(len(pos), np.int64)
        remap[used] = np.arange(len(used))
        faces = remap[faces]
        sidx, sw, pos = sidx[used], sw[used], pos[used]
        interp = lambda field: np.einsum("vk,vk...->v...", sw, field[sidx])  # noqa: E731
        normal = interp(self.normals)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        verts = pos + interp(ease)[:, None] * normal
        verts = _smooth(verts, faces, pos, normal, clearance=0.003)
        W = interp(self.body.weights)
        W /= W.sum(1, keepdims=True)
        part_of_vertex = np.argmax(interp(self.part_weights), 1)
        part = np.array([np.bincount(part_of_vertex[t], minlength=len(PARTS)).argmax() for t in faces], np.int64)
        return Garment(name, verts, faces, W, np.clip(interp(pin), 0.0, 1.0), part, sidx, sw)


def _largest_component(faces: np.ndarray, n: int) -> np.ndarray:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = connected_components(A, directed=False)
    flab = lab[faces[:, 0]]
    return faces[flab == np.bincount(flab).argmax()]


def _smooth(verts, faces, skin, normal, clearance: float, rounds: int = 3, lam: float = 0.5) -> np.ndarray:
    """A few rounds of Laplacian smoothing (the cloth bridges the navel, skin creases and the
    like), never closer to the skin than ``clearance`` along the normal."""
    n = len(verts)
    e = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1), axis=0)
    deg = np.bincount(e.ravel(), minlength=n).astype(float)
    V = verts.copy()
    for _ in range(rounds):
        acc = np.zeros_like(V)
        np.add.at(acc, e[:, 0], V[e[:, 1]])
        np.add.at(acc, e[:, 1], V[e[:, 0]])
        V = (1 - lam) * V + lam * acc / np.maximum(deg, 1)[:, None]
        h = np.einsum("ij,ij->i", V - skin, normal)
        V = V + np.maximum(clearance - h, 0.0)[:, None] * normal
    return V


def rest_normals(g: Garment) -> np.ndarray:
    return vertex_normals(g.vertices, g.faces)
