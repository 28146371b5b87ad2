"""Procedural garments on a skinned body: per-vertex clothing displacements in the rest pose.

Four outfit types, CAPE's order (:data:`capenet.data.layout.OUTFITS`): ``shortlong``,
``shortshort``, ``longshort``, ``longlong`` (upper garment short/long sleeves, then lower
garment short/long legs). One *garment instance* is an outfit type plus a :class:`GarmentStyle`
drawn from a ``numpy.random.Generator``. :meth:`GarmentInstance.displacements` maps local joint
rotations (body frame, as ``Body.smpl_pose_to_rotmats`` gives them) to displacements ``d``
(B, V, 3), metres, in the body's REST (T-pose) frame; the clothed rest mesh is
``body.vertices + d`` and the posed clothed mesh is its linear-blend skinning with the body's
weights.

Design goals (measured by ``python -m capenet.data.synthetic --stats``): the data must be
learnable by CAPE (an 18-d latent plus the pose) and clearly pose-dependent, while still
reading as clothing.

* **Compact style**: nine smooth unit parameters (:data:`STYLE_DIMS`): upper and lower
  looseness, stiffness, shirt hem height, sleeve and leg length within the outfit's range,
  waistband height, wrinkle amplitude and wrinkle pattern (one phase that shifts the whole
  static-wrinkle pattern, i.e. two fixed quadrature fields with coefficients amplitude × cos /
  sin). Every physical quantity is a smooth function of them (:meth:`GarmentInstance._derive`);
  wrinkle patterns and fold phases are fixed (per outfit for the folds). Pose effects are
  defined relative to the rest pose where the rest shape would otherwise carry a style-dependent
  copy of them (sliding, the hem lift of the T-pose arms). An 18-component PCA of rest shapes
  leaves ≈0.5 mm per garment vertex on held-out styles.
* **A function of the pose only**: everything is computed from the rotations of CAPE's 14
  condition joints (the others are taken as identity); the velocity lag of :meth:`sequence`
  is off unless ``style.swing`` > 0.

How a frame is built (all vectorised numpy):

* **Regions** come from body-relative coordinates computed once per body
  (:class:`BodyGeometry`): arc length along each arm (shoulder → elbow → wrist) and leg
  (hip → knee → ankle) polyline, height and angle on a torso cylinder, distance from a neck
  point, a per-vertex tube axis (skinning-weighted bone directions), smoothed normals and the
  local concavity. Skinning weights blend the limb and torso rules (no cracks where they meet).
  The shirt covers the torso from a neckline down to its hem and each arm to the sleeve hem;
  the lower garment covers the torso below the waist and each leg to its hem. Hands, feet, head
  and neck are exactly zero.
* **Rest shape**: ease (a constant gap) plus *drape*: on each tube (torso, arms, legs) the
  cloth hangs from the widest point above (a running maximum of the radius down the tube), so a
  loose shirt stands off the belly under the bust, the lumbar back and the waist; trousers hang
  straight from the seat and thigh. Static wrinkles, a lip at the hems, the gap narrowing into
  each hem (a band), a tight waistband, cuffs on long sleeves and on loose trousers. Cloth is
  offset along smoothed normals, so it bridges the navel and skin creases.
* **Gravity** (−Z in the posed frame) is expressed in each vertex's rest frame with the
  transpose of its blended skinning rotation and split along / across the vertex's tube axis.
  Across: the loose tube hangs, i.e. it is translated by ``sag · g⊥`` — it rests on the top of a
  limb (or of the torso bent over) and stands off below by up to twice the sag (several cm for
  loose garments), the tangential part sliding round the tube. Along: the cloth slides down the
  tube (sleeves towards the hand or, arms raised, towards the shoulder; trousers towards the hip
  when the thigh is raised; the shirt along the torso when bending), up to 5 cm, and sleeve
  hems move with it.
* **Pulled hems**: raising the arms lifts the shirt hem (6–13 cm, more on the raised side) and
  the lower shirt slides up with it while the cloth over chest and belly is pulled taut; a
  forward bend (and flexed hips) lifts the back hem; the elbow pulls a long sleeve's cuff back
  and a raised arm lets it slide down the forearm; knee and hip flexion pull trouser and shorts
  legs up (their hem and the cloth of the shin and thigh); standing, long trousers break over
  the foot and long sleeves bunch above a cuff they slid onto.
* **Twist**: the shirt hangs from the shoulders, so when the torso twists its lower part turns
  with the chest rather than with the waist under it (tangential, up to several cm), plus
  diagonal folds around the waist.
* **Bends**: for each bending joint (elbows, knees, hips, shoulders with collars, the spine)
  the local rotation gives a bend angle φ and the direction the child bone moves to; the inside
  of the bend gets compression folds (rings of bumps along the bone, amplitude ∝ (1 − cos φ),
  1–3 cm for loose garments) and the outside is stretched (less ease, drape and sag). Arms
  forward pull the back of the shirt taut and fold the chest.
* **Contact**: deep in a bend (elbow/knee past ~70°, hip past ~45°, deep forward bends) the
  crease itself is squeezed flat (the bunching moves to its flanks), an arm hanging close to the
  torso squeezes the cloth between inner arm and torso side, and nothing slides across a bent
  joint's crease or the crotch; this keeps the posed clothed surface out of the posed body where
  linear blend skinning folds skin onto skin.
* **Never inside**: every garment vertex (coverage ≥ 0.5) has a normal component of at least
  ``clearance`` (2 mm) along the body's true vertex normal, no vertex has a negative one; normal
  gaps are capped by the free space along the normal in the rest pose (so facing surfaces such as
  the inner thighs cannot cross); the tangential part is at most :data:`TANGENT_RATIO` × the gap,
  :data:`TANGENT_MAX` (5 cm), and what the local concavity allows (sliding ``t`` sinks the cloth
  by about κ t² / 2); sliding fades out towards every hem, so neighbouring cloth of the other
  garment or bare skin is not sheared.

Cost: about 3–4 ms per frame for the 13,718-vertex default body (≈3,800 candidate vertices),
plus ~2 s once per body for :class:`BodyGeometry`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from cape_addon.core.body import CONDITION_JOINTS, Body, SMPL_JOINT_NAMES, forward_kinematics
from cape_addon.core.geometry import closest_point_barycentric, vertex_normals
from cape_addon.core.rotations import matrix_to_quaternion

from .layout import OUTFITS
from .motions import lowpass

J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
CLEARANCE = 0.002  # metres: minimum normal offset of every garment vertex
GRAVITY = np.array([0.0, 0.0, -1.0])  # posed (world) frame of a Z-up body
GARMENT_VERSION = 2


# ============================================================================ geometry helpers
class SurfaceDistance:
    """Signed distance to a closed triangle mesh (positive outside), via the closest point on
    the k triangles with the nearest centroids; the sign comes from the vertex normals
    interpolated at the closest point."""

    def __init__(self, V: np.ndarray, F: np.ndarray, k: int = 12):
        from scipy.spatial import cKDTree

        self.V = np.asarray(V, dtype=np.float64)
        self.F = np.asarray(F)
        self.N = vertex_normals(self.V, self.F)
        self.tree = cKDTree(self.V[self.F].mean(1))
        self.k = k

    def __call__(self, P: np.ndarray) -> np.ndarray:
        P = np.asarray(P, dtype=np.float64)
        _, idx = self.tree.query(P, k=self.k)
        tri = self.F[idx]  # (n, k, 3)
        a, b, c = (self.V[tri[..., i]] for i in range(3))
        bary = closest_point_barycentric(P[:, None, :], a, b, c)
        q = bary[..., :1] * a + bary[..., 1:2] * b + bary[..., 2:] * c
        d = np.linalg.norm(P[:, None, :] - q, axis=-1)
        best = d.argmin(1)
        r = np.arange(len(P))
        qb, bb, tb = q[r, best], bary[r, best], tri[r, best]
        n = np.einsum("ni,nij->nj", bb, self.N[tb])
        sign = np.where(np.einsum("ni,ni->n", P - qb, n) < 0, -1.0, 1.0)
        return sign * d[r, best]


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def soft_relu(x, eps=0.001):
    """Smooth max(0, x) (metres; ``eps`` sets the rounding)."""
    return 0.5 * (x + np.sqrt(x * x + eps * eps))


def _unit(v, eps=1e-12):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


# ============================================================================ body geometry
@dataclass
class Tube:
    """Cylindrical coordinates of candidate vertices around a limb or torso axis."""

    s: np.ndarray  # (n,) along the axis, metres (arc length from the first joint)
    theta: np.ndarray  # (n,) angle around the axis, 0 = front of the body
    r: np.ndarray  # (n,) distance from the axis
    rho: np.ndarray  # (n, 3) unit radial direction
    facing: np.ndarray  # (n,) clip(normal · rho, 0, 1)
    axis_dir: np.ndarray  # (n, 3) local axis direction (rest)


def _polyline_coords(P: np.ndarray, pts: np.ndarray, N: np.ndarray) -> Tube:
    """Tube coordinates of points ``P`` around a polyline ``pts`` (k, 3) (first and last
    segments extend beyond their ends)."""
    best_d = np.full(len(P), np.inf)
    s = np.zeros(len(P))
    foot = np.zeros_like(P)
    adir = np.zeros_like(P)
    cum = 0.0
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        L = np.linalg.norm(b - a)
        d = (b - a) / L
        t = (P - a) @ d
        lo = -np.inf if i == 0 else 0.0
        hi = np.inf if i == len(pts) - 2 else L
        tc = np.clip(t, lo, hi)
        f = a + tc[:, None] * d
        dist = np.linalg.norm(P - f, axis=1)
        m = dist < best_d
        best_d[m] = dist[m]
        s[m] = cum + tc[m]
        foot[m] = f[m]
        adir[m] = d
        cum += L
    radial = P - foot
    rho = _unit(radial)
    front = np.array([0.0, -1.0, 0.0])
    fperp = _unit(front - (adir @ front)[:, None] * adir)
    side = np.cross(adir, fperp)
    theta = np.arctan2(np.einsum("ni,ni->n", rho, side), np.einsum("ni,ni->n", rho, fperp))
    facing = np.clip(np.einsum("ni,ni->n", N, rho), 0.0, 1.0)
    return Tube(s=s, theta=theta, r=best_d, rho=rho, facing=facing, axis_dir=adir)


def _running_max_gap(tube: Tube, member: np.ndarray, s0: float, s1: float, ds: float = 0.01,
                     n_theta: int = 36) -> np.ndarray:
    """Gap between a cloth hanging from the widest point and the body, per vertex, on a tube.

    The radius is binned over (s, θ) using the vertices with ``member`` True; along s (from
    ``s0`` towards ``s1``) a running maximum gives the radius of cloth that falls straight from
    the widest section; the gap is that minus the vertex's radius (0 outside [s0, s1])."""
    nb = int(np.ceil(abs(s1 - s0) / ds)) + 1
    sgn = 1.0 if s1 >= s0 else -1.0
    si = np.clip(((tube.s - s0) * sgn / ds).astype(int), 0, nb - 1)
    ti = ((tube.theta + np.pi) / (2 * np.pi) * n_theta).astype(int) % n_theta
    grid = np.zeros((nb, n_theta))
    inside = member & ((tube.s - s0) * sgn >= 0) & ((tube.s - s1) * sgn <= 0)
    np.maximum.at(grid, (si[inside], ti[inside]), tube.r[inside])
    # smooth around θ (circular) and carry the maximum down the tube
    g = np.maximum(grid, 0.5 * (np.roll(grid, 1, 1) + np.roll(grid, -1, 1)))
    g = np.maximum.accumulate(g, axis=0)
    g = 0.25 * np.roll(g, 1, 1) + 0.5 * g + 0.25 * np.roll(g, -1, 1)
    # bilinear lookup in s
    fs = np.clip((tube.s - s0) * sgn / ds, 0, nb - 1)
    i0 = np.floor(fs).astype(int)
    i1 = np.minimum(i0 + 1, nb - 1)
    w = fs - i0
    R = (1 - w) * g[i0, ti] + w * g[i1, ti]
    gap = np.clip(R - tube.r, 0.0, None)
    within = ((tube.s - s0) * sgn >= 0) & ((tube.s - s1) * sgn <= 0)
    return np.where(within, gap, 0.0)


#: bending joints: name, child joint (bone direction), envelope radius (m), zone joints, and
#: contact (φ0, Δφ, p): from φ0 over Δφ (radians) the inside of the bend goes into contact and
#: the cloth there is squeezed flat, over envelope^p (p large: only the crease itself)
BEND_JOINTS = (
    ("L_Elbow", "L_Wrist", 0.09, ("L_Shoulder", "L_Elbow", "L_Wrist"), (1.2, 0.8, 3.0)),
    ("R_Elbow", "R_Wrist", 0.09, ("R_Shoulder", "R_Elbow", "R_Wrist"), (1.2, 0.8, 3.0)),
    ("L_Knee", "L_Ankle", 0.115, ("L_Hip", "L_Knee", "L_Ankle"), (1.2, 0.8, 3.0)),
    ("R_Knee", "R_Ankle", 0.115, ("R_Hip", "R_Knee", "R_Ankle"), (1.2, 0.8, 3.0)),
    ("L_Hip", "L_Knee", 0.15, ("L_Hip", "Pelvis", "Spine1", "L_Knee"), (0.8, 0.7, 1.0)),
    ("R_Hip", "R_Knee", 0.15, ("R_Hip", "Pelvis", "Spine1", "R_Knee"), (0.8, 0.7, 1.0)),
    ("L_Shoulder", "L_Elbow", 0.10, ("L_Shoulder", "L_Collar", "Spine3", "Spine2", "L_Elbow"), None),
    ("R_Shoulder", "R_Elbow", 0.10, ("R_Shoulder", "R_Collar", "Spine3", "Spine2", "R_Elbow"), None),
    ("Spine2", "Spine3", 0.16, ("Pelvis", "Spine1", "Spine2", "Spine3", "L_Hip", "R_Hip"), (0.8, 0.6, 3.0)),
)


class BodyGeometry:
    """Everything about a body the garments need, computed once per body."""

    def __init__(self, body: Body):
        self.body = body
        V, Jp = body.vertices, body.joints
        self.V_all = V
        self.N_all = vertex_normals(V, body.faces)
        self.n_vertices = len(V)
        self._candidates()
        P, N = self.P, self.N

        # smoothed normals (Gaussian, ~1.5 cm, same-side neighbours only): the direction cloth
        # is offset along, so that it bridges the navel, skin creases and the like
        self.Ns = self._smooth_normals()

        # ------------------------------------------------------------ memberships
        self.a_arm = {s: self._wsum(f"{s}_Shoulder", f"{s}_Elbow", f"{s}_Wrist", f"{s}_Hand")[self.idx] for s in "LR"}
        self.a_leg = {s: self._wsum(f"{s}_Hip", f"{s}_Knee", f"{s}_Ankle", f"{s}_Foot")[self.idx] for s in "LR"}

        # ------------------------------------------------------------ limb tubes
        self.arm, self.leg, self.arm_len, self.leg_len = {}, {}, {}, {}
        for s in "LR":
            pts = Jp[[J[f"{s}_Shoulder"], J[f"{s}_Elbow"], J[f"{s}_Wrist"]]]
            self.arm[s] = _polyline_coords(P, pts, N)
            self.arm_len[s] = (float(np.linalg.norm(pts[1] - pts[0])), float(np.linalg.norm(pts[2] - pts[1])))
            pts = Jp[[J[f"{s}_Hip"], J[f"{s}_Knee"], J[f"{s}_Ankle"]]]
            self.leg[s] = _polyline_coords(P, pts, N)
            self.leg_len[s] = (float(np.linalg.norm(pts[1] - pts[0])), float(np.linalg.norm(pts[2] - pts[1])))

        self._torso_and_landmarks()
        self._drapes()
        self.bends = [self._bend_zone(*row) for row in BEND_JOINTS]
        self._armpits()
        self._axes_and_zones()

        # ------------------------------------------------------------ static wrinkle patterns
        self.wrinkle_fields = self._wrinkle_fields()

        # ------------------------------------------------------------ concavity (for sliding)
        self.concave = self._concavity()

        # ------------------------------------------------------------ free space along normals
        self.free = self._free_space()

    def _wsum(self, *names) -> np.ndarray:
        """(V,) summed skinning weight of the named joints, every body vertex."""
        return self.body.weights[:, [J[n] for n in names]].sum(1)

    def _candidates(self) -> None:
        """The zero regions (hands, feet, head, the neck above the collar) and the candidate
        garment vertices ``idx`` with their positions ``P`` (n, 3) metres, normals ``N`` (n, 3)
        and skinning weights ``W`` (n, 24)."""
        V, Jp = self.body.vertices, self.body.joints
        wsum = self._wsum
        self.hand = wsum("L_Wrist", "R_Wrist", "L_Hand", "R_Hand") > 0.5
        self.foot = wsum("L_Ankle", "R_Ankle", "L_Foot", "R_Foot") > 0.5
        self.head = wsum("Head") > 0.5
        self.neck = wsum("Neck") > 0.5
        excluded = self.hand | self.foot | self.head
        # neck vertices well above the collar line never carry cloth
        self.neck_z = float(Jp[J["Neck"], 2])
        excluded |= self.neck & (V[:, 2] > self.neck_z - 0.005)
        self.idx = np.where(~excluded)[0]  # candidate garment vertices
        self.P, self.N, self.W = V[self.idx], self.N_all[self.idx], self.body.weights[self.idx]

    def _torso_and_landmarks(self) -> None:
        """The torso cylinder (height as its s), landmark heights (m), the neck point with each
        vertex's distance and angle from it, and the arm, leg and torso memberships."""
        V, Jp, P, N = self.body.vertices, self.body.joints, self.P, self.N
        # ------------------------------------------------------------ torso cylinder
        self.z = P[:, 2]
        self.torso_y = float(0.5 * (Jp[J["Pelvis"], 1] + Jp[J["Neck"], 1])) - 0.01
        bottom = np.array([0.0, self.torso_y, 0.0])
        top = np.array([0.0, self.torso_y, 3.0])
        self.torso = _polyline_coords(P, np.stack([bottom, top]), N)
        self.torso.s = P[:, 2].copy()  # height
        self.x = P[:, 0]

        # ------------------------------------------------------------ landmarks
        self.z_shoulder = float(Jp[J["L_Shoulder"], 2])
        self.z_hip = float(Jp[J["L_Hip"], 2])
        self.z_spine1 = float(Jp[J["Spine1"], 2])
        self.z_crotch = float(V[(np.abs(V[:, 0]) < 0.01) & (V[:, 2] > 0.3 * V[:, 2].max()), 2].min())
        self.neck_point = np.array([0.0, Jp[J["Neck"], 1] - 0.005, Jp[J["Neck"], 2] + 0.01])
        d = P - self.neck_point
        self.neck_dist = np.linalg.norm(d, axis=1)
        self.neck_theta = np.arctan2(d[:, 0], -d[:, 1])  # 0 = front
        arms = self.a_arm["L"] + self.a_arm["R"]
        legs = self.a_leg["L"] + self.a_leg["R"]
        self.torso_member = (arms < 0.5)
        self.arms, self.legs = arms, legs

    def _drapes(self) -> None:
        """The drape fields (gaps, metres, per candidate vertex) of a cloth hanging from the
        widest point above: shirt and seat on the torso, sleeves and trouser legs."""
        z_armpit = self.z_shoulder - 0.07
        t_mem = self.torso_member & (self.legs < 0.5)
        self.drape_shirt = _running_max_gap(self.torso, self.torso_member, z_armpit, self.z_crotch - 0.05) \
            * self.torso.facing
        self.drape_seat = _running_max_gap(self.torso, t_mem, self.z_spine1 + 0.08, self.z_crotch) * self.torso.facing
        self.drape_sleeve, self.drape_leg = {}, {}
        for s in "LR":
            L1, L2 = self.arm_len[s]
            self.drape_sleeve[s] = _running_max_gap(self.arm[s], self.a_arm[s] > 0.5, 0.03, L1 + L2, n_theta=16) \
                * self.arm[s].facing
            l1, l2 = self.leg_len[s]
            self.drape_leg[s] = _running_max_gap(self.leg[s], self.a_leg[s] > 0.5, 0.06, l1 + l2, n_theta=24) \
                * self.leg[s].facing

    def _bend_zone(self, name, child, radius, zone, contact) -> dict:
        """One bending joint (a row of :data:`BEND_JOINTS`): its rest bone direction ``b`` (3,),
        the candidate vertices ``sel`` in its envelope and their axial ``t`` (metres), radial
        ``rho`` (unit) and angle ``theta`` coordinates about the bone, and the envelope ``env``."""
        Jp, P = self.body.joints, self.P
        j, c = J[name], J[child]
        b = Jp[c] - Jp[j]
        if name.endswith("Shoulder"):
            b = np.array([1.0 if name[0] == "L" else -1.0, 0.0, 0.0])
        if name == "Spine2":
            b = np.array([0.0, 0.0, 1.0])
        b = b / np.linalg.norm(b)
        rel = P - Jp[j]
        t = rel @ b
        radial = rel - t[:, None] * b
        rho = _unit(radial)
        zw = self._wsum(*zone)[self.idx]
        if name.endswith("Hip") or name.endswith("Shoulder"):
            sx = 1.0 if name[0] == "L" else -1.0
            zw = zw * smoothstep((sx * P[:, 0] + 0.02) / 0.06)
        if name == "Spine2":
            env = np.exp(-(t / radius) ** 2) * (1 - np.clip(self.arms, 0, 1)) \
                * smoothstep((P[:, 2] - self.z_crotch) / 0.1)
        else:
            env = np.exp(-(np.linalg.norm(rel, axis=1) / radius) ** 2)
        env = env * np.clip(zw, 0, 1)
        sel = np.where(env > 2e-3)[0]
        ref = np.array([0.0, -1.0, 0.0]) if abs(b[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
        fperp = _unit(ref - (ref @ b) * b)
        side = np.cross(b, fperp)
        theta = np.arctan2(rho[sel] @ side, rho[sel] @ fperp)
        return dict(name=name, joint=j, b=b, sel=sel, t=t[sel], rho=rho[sel],
                    theta=theta, env=env[sel], radius=radius, contact=contact)

    def _armpits(self) -> None:
        """Armpit contact zones (0..1 per candidate vertex, per side): where the inner upper arm
        and the side of the torso meet when the arm hangs close."""
        Jp, P, N = self.body.joints, self.P, self.N
        self.armpit = {}
        for s, sx in (("L", 1.0), ("R", -1.0)):
            xs = float(Jp[J[f"{s}_Shoulder"], 0]) * sx
            zs = float(Jp[J[f"{s}_Shoulder"], 2])
            lateral = np.clip(N[:, 0] * sx, 0, 1)
            torso_side = (1 - np.clip(self.a_arm[s], 0, 1)) * smoothstep((sx * P[:, 0] - (xs - 0.07)) / 0.04) \
                * smoothstep((zs - 0.01 - P[:, 2]) / 0.03) * smoothstep((P[:, 2] - (zs - 0.38)) / 0.06) \
                * np.sqrt(lateral)
            arm = self.arm[s]
            inner = np.clip(arm.rho[:, 2] * -1.0, 0, 1)
            arm_side = np.clip(self.a_arm[s], 0, 1) * np.sqrt(inner) * (1 - smoothstep((arm.s - 0.26) / 0.06))
            self.armpit[s] = np.clip(torso_side + arm_side, 0, 1)

    def _axes_and_zones(self) -> None:
        """Per-vertex tube axes (for gravity) and the upper torso, crotch and shirt-follow zones."""
        Jp, P = self.body.joints, self.P
        arms = self.arms
        # ------------------------------------------------------------ tube axes (for gravity)
        # per vertex, the rest direction of the bones it moves with, blended by skinning weight;
        # torso and legs point down, arms out to the hand (only the line matters: the sag uses
        # (g·a) a and g − (g·a) a, both unchanged when a flips)
        down = np.array([0.0, 0.0, -1.0])
        bone_dir = np.tile(down, (24, 1))
        for s in "LR":
            for j, c in (("Collar", "Shoulder"), ("Shoulder", "Elbow"), ("Elbow", "Wrist"), ("Wrist", "Hand"),
                         ("Hip", "Knee"), ("Knee", "Ankle")):
                bone_dir[J[f"{s}_{j}"]] = _unit(Jp[J[f"{s}_{c}"]] - Jp[J[f"{s}_{j}"]])
            bone_dir[J[f"{s}_Ankle"]] = bone_dir[J[f"{s}_Knee"]]
        self.bone_dir = bone_dir
        self.axis = _unit(self.W @ bone_dir)

        # upper torso (armpit to shoulder level), where reaching arms pull the shirt
        self.upper_torso = (1 - np.clip(arms, 0, 1)) * smoothstep((self.z - (self.z_shoulder - 0.36)) / 0.08) \
            * smoothstep((self.z_shoulder + 0.02 - self.z) / 0.06)
        # the crotch: the inner thighs meet, nothing slides there (linear blend skinning folds it)
        self.crotch = np.exp(-((P[:, 0] / 0.06) ** 2 + ((P[:, 2] - self.z_crotch) / 0.08) ** 2))
        # where a shirt turns with the chest rather than with the skin under it (lower torso)
        self.shirt_follow = smoothstep((float(Jp[J["Spine3"], 2]) - self.z) / 0.25)

    def _smooth_normals(self, sigma: float = 0.015) -> np.ndarray:
        from scipy.spatial import cKDTree

        tree = cKDTree(self.V_all)
        nb = tree.query_ball_point(self.P, 2.5 * sigma)
        Ns = np.zeros_like(self.P)
        for i, js in enumerate(nb):
            js = np.asarray(js)
            Nj = self.N_all[js]
            w = np.exp(-np.sum((self.V_all[js] - self.P[i]) ** 2, 1) / (2 * sigma ** 2)) * (Nj @ self.N[i] > 0.2)
            Ns[i] = w @ Nj
        Ns = _unit(Ns)
        return np.where((np.einsum("ij,ij->i", Ns, self.N) > 0.3)[:, None], Ns, self.N)

    def _wrinkle_fields(self, folds: int = 8, lam: float = 0.09):
        """The static wrinkle pattern in quadrature pairs (cos, sin of its phase): torso, arms,
        legs, each (2, n), metres per unit amplitude. Weighted by how free a medium-loose cloth
        hangs there (the drape fields, plus a little everywhere), fixed for all garments."""
        ph = np.random.default_rng(71).uniform(0, 2 * np.pi, 8)
        arms = np.clip(self.arms, 0, 1)
        th, z = self.torso.theta, self.z
        out_t, out_a, out_l = [], [], []
        w_t = (1 - arms) * (0.55 * self.drape_shirt + 0.004)
        for shift in (0.0, 0.5 * np.pi):
            wt = 0.65 * np.sin(folds * th + ph[0] + shift + 0.8 * np.sin(2 * np.pi * z / (3 * lam) + ph[1])) \
                + 0.35 * np.sin((folds + 3) * th + ph[6] + shift + 2 * np.pi * z / (2 * lam))
            out_t.append(wt * w_t)
            wa = np.zeros(len(self.P))
            wl = np.zeros(len(self.P))
            for s in "LR":
                a = self.arm[s]
                w_a = self.a_arm[s] * (0.45 * self.drape_sleeve[s] + 0.005) * smoothstep(a.s / 0.08)
                wa = wa + w_a * (0.5 * np.sin(2 * np.pi * a.s / lam + 2 * a.theta + ph[2] + shift)
                                 + 0.5 * np.sin(3 * a.theta + ph[5] + shift + 2 * np.pi * a.s / (3 * lam)))
                lg = self.leg[s]
                w_l = self.a_leg[s] * (0.45 * self.drape_leg[s] + 0.004)
                wl = wl + w_l * (np.sin(3 * lg.theta + ph[3] + shift + 2 * np.pi * lg.s / (4 * lam))
                                 + 0.3 * np.sin(2 * np.pi * lg.s / lam + 2 * lg.theta + ph[4] + shift))
            out_a.append(wa)
            out_l.append(wl)
        return np.stack(out_t), np.stack(out_a), np.stack(out_l)

    def _concavity(self, radius: float = 0.05, inner: float = 0.02) -> np.ndarray:
        """Concave normal curvature (1/m, ≥ 0) of the surface cloth lies on, around each
        candidate vertex at a few cm scale: the largest 2h / d² of the body points between
        ``inner`` and ``radius`` away at height h above the (smoothed) tangent plane, averaged
        over 2 cm (pits smaller than ``inner``, such as the navel, are bridged by the cloth and
        do not count; other surfaces nearby, the other thigh or the torso under the arm, do).
        Cloth sliding a distance t along the surface sinks by about κ t² / 2."""
        from scipy.spatial import cKDTree

        V = self.V_all
        nb = cKDTree(V).query_ball_point(self.P, radius)
        raw = np.zeros(len(self.P))
        for i, js in enumerate(nb):
            q = V[js] - self.P[i]
            d2 = np.einsum("ij,ij->i", q, q)
            m = d2 > inner ** 2
            if m.any():
                raw[i] = max(0.0, float((2.0 * (q[m] @ self.Ns[i]) / d2[m]).max()))
        tree = cKDTree(self.P)
        return np.array([raw[js].mean() for js in tree.query_ball_point(self.P, 0.02)])

    def _free_space(self, steps=np.arange(0.004, 0.081, 0.004)) -> np.ndarray:
        """Distance along each candidate vertex's normal to the first point inside the body
        (rest pose), ``inf`` where the ray stays outside for 8 cm."""
        sd = SurfaceDistance(self.body.vertices, self.body.faces)
        n = len(self.P)
        pts = (self.P[:, None, :] + steps[None, :, None] * self.N[:, None, :]).reshape(-1, 3)
        inside = (sd(pts) < 0).reshape(n, len(steps))
        first = np.where(inside.any(1), steps[np.argmax(inside, 1)], np.inf)
        return first


_GEOM_CACHE: dict = {}


def body_geometry(body: Body) -> BodyGeometry:
    key = (id(body), body.topology_hash, float(body.vertices.sum()))
    g = _GEOM_CACHE.get(key)
    if g is None:
        g = BodyGeometry(body)
        _GEOM_CACHE.clear()
        _GEOM_CACHE[key] = g
    return g


# ============================================================================ styles
#: the sampled style dimensions, each a unit variable in [0, 1] (see :class:`GarmentStyle`); the
#: outfit type is a separate, discrete choice (CAPE's one-hot condition)
STYLE_DIMS = ("loose_top", "loose_bottom", "stiffness", "shirt_hem", "sleeve_len", "leg_len", "waist",
              "wrinkle_amp", "wrinkle_pattern")

#: fixed per outfit (index of :data:`OUTFITS`): neckline radius and front scoop (m)
OUTFIT_DESIGN = (
    dict(neck=0.088, scoop=0.030),  # shortlong
    dict(neck=0.085, scoop=0.045),  # shortshort
    dict(neck=0.080, scoop=0.015),  # longshort
    dict(neck=0.082, scoop=0.025),  # longlong
)
#: fixed phases of the pose folds, per outfit and bending joint
FOLD_PHASES = np.random.default_rng(72).uniform(0, 2 * np.pi, (len(OUTFITS), len(BEND_JOINTS)))
TANGENT_RATIO = 3.0  # tangential part at most this × the normal part ...
TANGENT_MAX = 0.05  # ... and 5 cm
HEM_WIDTH = 0.03  # coverage ramp across a hem (m)
EDGE_FADE = 0.06  # sliding fades out over this distance inside a hem (m)
HEM_TIGHT = 0.5  # fraction of the gap left at a hem


@dataclass
class GarmentStyle:
    """Style of one garment instance: the outfit plus nine continuous unit parameters
    (:data:`STYLE_DIMS`, all in [0, 1]).

    Every length, gap and effect strength is a smooth function of these (see
    :meth:`GarmentInstance._derive`); the static wrinkle pattern is fixed (the pattern parameter
    shifts all its phases together, 2π · pattern, i.e. it blends two fixed quadrature fields) and
    the fold phases are fixed per outfit, so rest shapes lie close to a low-dimensional space.
    ``gravity``, ``folds`` and ``swing`` are effect gains, not sampled (tests switch single
    effects off with them; ``swing`` > 0 turns on the cloth lag of
    :meth:`GarmentInstance.sequence`)."""

    outfit: int
    long_sleeves: bool
    long_legs: bool
    loose_top: float = 0.4  # 0 tight … 1 very loose: ease, drape, sag, folds of the upper garment
    loose_bottom: float = 0.4  # same for the lower garment
    stiffness: float = 0.5  # 0 soft (hangs more, short folds) … 1 stiff (taut, longer folds)
    shirt_hem: float = 0.5  # hem height in the rest (T-) pose: hip joint − 0.5 cm … + 9.5 cm
    sleeve_len: float = 0.5  # within the outfit's range (short: 32–62 % of the upper arm, long: 90–100 % of the forearm)
    leg_len: float = 0.5  # within the outfit's range (shorts: 32–60 % of the thigh; trousers: 88–98 % of the shin)
    waist: float = 0.5  # waistband height: Spine1 joint − 1 cm … + 6 cm
    wrinkle_amp: float = 0.5  # static wrinkles (their depth also grows with looseness)
    wrinkle_pattern: float = 0.0  # [0, 1): phase shift of the static wrinkle pattern
    gravity: float = 1.0  # gain of the gravity sag and sliding
    folds: float = 1.0  # gain of the bend folds
    swing: float = 0.0  # cloth lag behind bone velocity, seconds (:meth:`GarmentInstance.sequence`)

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in d.items()}

    def vector(self) -> np.ndarray:
        """The sampled dimensions (:data:`STYLE_DIMS`) as a vector."""
        return np.array([getattr(self, k) for k in STYLE_DIMS])


def sample_style(rng: np.random.Generator, outfit: int, geom: BodyGeometry | None = None) -> GarmentStyle:
    """Draw a garment style for outfit index ``outfit`` (order of :data:`OUTFITS`): looseness
    from Beta(1.6, 1.8) (more tight-ish than baggy), the other unit parameters uniform. (The
    body-dependent ranges are applied by the instance; ``geom`` is accepted for compatibility.)"""
    name = OUTFITS[outfit]
    u = rng.random(len(STYLE_DIMS))
    u[0] = rng.beta(1.6, 1.8)
    u[1] = rng.beta(1.6, 1.8)
    return GarmentStyle(outfit=int(outfit), long_sleeves=name.startswith("long"), long_legs=name.endswith("long"),
                        **{k: float(v) for k, v in zip(STYLE_DIMS, u)})


# ============================================================================ garments
def _cover(delta, width):
    """Soft coverage from the signed distance inside a hem (0.5 exactly at the hem)."""
    return smoothstep(delta / width + 0.5)


def _lip(delta, h, at=0.01, w=0.008):
    return h * np.exp(-(((delta - at) / w) ** 2))


def _bend_params(R_local: np.ndarray, b: np.ndarray):
    """Bend amount (1 − cos φ)/2, inside direction k (unit, ⟂ b) and twist angle about b of
    (B, 3, 3) rotations acting on rest bone direction ``b`` (φ = arccos(1 − 2·amount))."""
    Rb = R_local @ b
    c = np.clip(Rb @ b, -1.0, 1.0)
    k = Rb - c[:, None] * b
    k = _unit(k)
    amount = 0.5 * (1.0 - c)
    # twist about b: swing-twist decomposition
    q = matrix_to_quaternion(R_local)
    tw = 2.0 * np.arctan2(q[:, 1:] @ b, q[:, 0])
    tw = (tw + np.pi) % (2 * np.pi) - np.pi
    return amount, k, tw


def _tangent(v, N):
    """Tangential part of vectors v (B, n, 3) at unit normals N (n, 3)."""
    return v - np.einsum("bni,ni->bn", v, N)[..., None] * N[None]


_CONDITION = np.zeros(24, bool)
_CONDITION[list(CONDITION_JOINTS)] = True


class GarmentInstance:
    """One outfit with one style on one body; maps poses to rest-frame displacements."""

    def __init__(self, geom: BodyGeometry, style: GarmentStyle, clearance: float = CLEARANCE):
        self.g = geom
        self.style = style
        self.clearance = clearance
        self.p = self._derive()
        self._static()

    # ------------------------------------------------------------ style → physical parameters
    def _derive(self) -> dict:
        g, st = self.g, self.style
        lt, lb, k = st.loose_top, st.loose_bottom, st.stiffness
        soft = 1.15 - 0.3 * k  # soft cloth hangs and slides more
        L1, L2 = g.arm_len["L"]
        l1, l2 = g.leg_len["L"]
        des = OUTFIT_DESIGN[st.outfit]
        gr = st.gravity * soft
        p = dict(
            shirt_hem=g.z_hip - 0.005 + 0.1 * st.shirt_hem,
            sleeve_hem=(L1 + L2 * (0.9 + 0.1 * st.sleeve_len)) if st.long_sleeves else L1 * (0.32 + 0.3 * st.sleeve_len),
            leg_hem=(l1 + l2 * (0.88 + 0.1 * st.leg_len)) if st.long_legs else l1 * (0.32 + 0.28 * st.leg_len),
            waist=g.z_spine1 - 0.01 + 0.07 * st.waist,
            neck=des["neck"], scoop=des["scoop"],
            shirt_ease=0.003 + 0.010 * lt, shirt_drape=0.15 + 0.8 * lt,
            sleeve_ease=0.003 + 0.008 * lt, sleeve_drape=0.2 + 0.5 * lt,
            pants_ease=0.003 + 0.009 * lb, seat_drape=0.2 + 0.6 * lb,
            leg_drape=(0.15 + 0.6 * lb) if st.long_legs else (0.25 + 0.5 * lb),
            pants_cuff=(0.75 * float(smoothstep((lb - 0.45) / 0.4))) if st.long_legs else 0.0,
            wrinkle_u=(0.2 + 0.5 * st.wrinkle_amp) * (0.4 + 1.2 * lt),
            wrinkle_l=(0.2 + 0.5 * st.wrinkle_amp) * (0.4 + 1.2 * lb),
            psi=2 * np.pi * st.wrinkle_pattern,
            fold_u=(0.006 + 0.024 * lt) * (1.15 - 0.3 * k) * st.folds,
            fold_l=(0.006 + 0.024 * lb) * (1.15 - 0.3 * k) * st.folds,
            fold_wavelength=0.055 + 0.03 * k, stretch=0.45 + 0.35 * k,
            # gravity: how far the cloth hangs across a tube (sag) and slides along it (slide)
            sag_torso=(0.008 + 0.065 * lt) * gr, sag_sleeve=(0.007 + 0.04 * lt) * gr,
            sag_leg=(0.007 + 0.04 * lb) * gr,
            sag_seat=(0.001 + 0.01 * lb) * gr,
            slide_torso=(0.01 + 0.055 * lt) * gr, slide_sleeve=(0.022 + 0.09 * lt) * gr,
            slide_leg=(0.01 + 0.068 * lb) * gr,
            # hems pulled by the pose
            hem_ride=0.063 + 0.046 * (1 - lt) + 0.023 * k,  # shirt hem, both arms overhead
            back_ride=0.06 + 0.036 * (1 - lt),  # back hem, 90° forward bend
            cuff_retract=0.04 if st.long_sleeves else 0.0,  # sleeve hem, elbow at 90°
            knee_ride=0.035 if st.long_legs else 0.015, hip_ride=0.025 if st.long_legs else 0.03,
            ride_cap=0.3 if st.long_legs else 0.2,  # at most this fraction of the leg length
            follow=0.7 + 0.3 * lt,  # how much of the chest's twist the lower shirt follows
            lip=0.0025,
        )
        return p

    # ------------------------------------------------------------ per-instance fields
    def _static(self):
        g, st, p = self.g, self.style, self.p
        n = len(g.P)
        arms, legs = np.clip(g.arms, 0, 1), np.clip(g.legs, 0, 1)
        body_part = np.clip(1 - arms - legs, 0, 1)
        # ---- upper garment gap (rest, before pose effects)
        drape_u = (1 - arms) * p["shirt_drape"] * g.drape_shirt
        ease_u = p["shirt_ease"] * (1 - arms) * (1 - 0.7 * np.clip(g.N[:, 2], 0, 1)) + arms * p["sleeve_ease"]
        for s in "LR":
            drape_u = drape_u + g.a_arm[s] * p["sleeve_drape"] * g.drape_sleeve[s]
        drape_u = np.minimum(drape_u, 0.05)
        # gravity amplitudes: nothing at the shoulders (the shirt hangs from them), full from
        # ~20 cm below; sleeves and legs from a few cm past the seam
        t_taper = smoothstep((g.z_shoulder - 0.02 - g.z) / 0.2)
        sag_u = (1 - arms) * p["sag_torso"] * t_taper
        slide_u = (1 - arms) * p["slide_torso"] * t_taper
        for s in "LR":
            a = g.a_arm[s] * smoothstep(g.arm[s].s / 0.08)
            sag_u = sag_u + a * p["sag_sleeve"]
            slide_u = slide_u + a * p["slide_sleeve"]
        if st.long_sleeves:  # a cuff gathers the sleeve at the wrist
            for s in "LR":
                cuff = 1.0 - g.a_arm[s] * 0.7 * smoothstep((g.arm[s].s - (p["sleeve_hem"] - 0.08)) / 0.06)
                drape_u, ease_u, sag_u = drape_u * cuff, ease_u * (0.5 + 0.5 * cuff), sag_u * cuff
        # static wrinkles: one fixed pattern (vertical folds on the torso, slanted rings on the
        # sleeves, twisted ones on the legs) over a fixed "how free the cloth hangs" weight; the
        # style only sets its two coefficients (amplitude × cos / sin of the pattern phase)
        wt, wa, wl = g.wrinkle_fields
        cu_w, su_w = np.cos(p["psi"]), np.sin(p["psi"])
        self.wr_u = p["wrinkle_u"] * (cu_w * wt[0] + su_w * wt[1] + cu_w * wa[0] + su_w * wa[1])
        self.ease_u, self.drape_u, self.sag_u, self.slide_u = ease_u, drape_u, sag_u, slide_u
        # ---- lower garment
        drape_l = body_part * p["seat_drape"] * g.drape_seat
        sag_l = body_part * p["sag_seat"]
        slide_l = np.zeros(n)
        for s in "LR":
            drape_l = drape_l + g.a_leg[s] * p["leg_drape"] * g.drape_leg[s]
            a = g.a_leg[s] * smoothstep((g.leg[s].s - 0.03) / 0.15)
            sag_l = sag_l + a * p["sag_leg"]
            slide_l = slide_l + a * p["slide_leg"]
        drape_l = np.minimum(drape_l, 0.035)
        ease_l = np.full(n, p["pants_ease"])
        if p["pants_cuff"] > 0:  # loose trousers gather at the ankle (joggers)
            for s in "LR":
                cuff = 1.0 - g.a_leg[s] * p["pants_cuff"] * smoothstep((g.leg[s].s - (p["leg_hem"] - 0.09)) / 0.07)
                drape_l, ease_l, sag_l = drape_l * cuff, ease_l * (0.5 + 0.5 * cuff), sag_l * cuff
        self.wr_l = p["wrinkle_l"] * (cu_w * wl[0] + su_w * wl[1])
        self.ease_l, self.drape_l, self.sag_l, self.slide_l = ease_l, drape_l, sag_l, slide_l
        # ---- rest-pose free-space cap on the normal gap
        self.cap = np.where(np.isfinite(g.free), np.maximum(0.45 * g.free - self.clearance, 0.0), 0.08)

    # ------------------------------------------------------------ pose features
    def _pose_features(self, rotmats: np.ndarray):
        """Global rotations, per-vertex rest-frame gravity and per-joint bend parameters, from
        the rotations of CAPE's 14 condition joints only (the others are taken as identity), so
        that the garment is a function of what the network is given."""
        body = self.g.body
        rotmats = np.where(_CONDITION[None, :, None, None], rotmats, np.eye(3))
        G = forward_kinematics(body.joints, body.parents, rotmats)[..., :3, :3]  # (B, 24, 3, 3)
        gj = np.einsum("bjki,k->bji", G, GRAVITY)  # G^T g per joint
        grest = _unit(np.einsum("vj,bji->bvi", self.g.W, gj))  # (B, n, 3)
        feats = {"G": G, "grest": grest}
        # twist of each joint about the vertical (swing-twist of its global rotation), blended
        q = matrix_to_quaternion(G)
        tw = 2.0 * np.arctan2(q[..., 3], q[..., 0])
        tw = (tw + np.pi) % (2 * np.pi) - np.pi
        feats["twist_chest"] = tw[:, J["Spine3"]]
        feats["twist_local"] = np.einsum("vj,bj->bv", self.g.W, tw)
        bends = []
        for bd in self.g.bends:
            name = bd["name"]
            if name.endswith("Shoulder"):
                col = J[name[0] + "_Collar"]
                R = rotmats[:, col] @ rotmats[:, bd["joint"]]
            elif name == "Spine2":
                R = rotmats[:, J["Spine1"]] @ rotmats[:, J["Spine2"]] @ rotmats[:, J["Spine3"]]
            else:
                R = rotmats[:, bd["joint"]]
            amount, k, tw = _bend_params(R, bd["b"])
            bends.append((amount, k, tw))
        feats["bends"] = bends
        # per-side scalars: upper-arm direction in the chest frame (up / out components),
        # gravity along the upper arm and the forearm (towards the hand), bend amounts
        sc = {}
        bone = self.g.bone_dir
        for s, sx in (("L", 1.0), ("R", -1.0)):
            R = rotmats[:, J[f"{s}_Collar"]] @ rotmats[:, J[f"{s}_Shoulder"]]
            d = R @ np.array([sx, 0.0, 0.0])
            sc[f"arm_up_{s}"] = d[:, 2]
            sc[f"arm_out_{s}"] = d[:, 0] * sx
            sc[f"arm_fwd_{s}"] = -d[:, 1]  # the body faces −Y
            sc[f"g_arm_{s}"] = gj[:, J[f"{s}_Shoulder"]] @ bone[J[f"{s}_Shoulder"]]
            sc[f"g_fore_{s}"] = gj[:, J[f"{s}_Elbow"]] @ bone[J[f"{s}_Elbow"]]
        names = [b["name"] for b in self.g.bends]
        for s in "LR":
            sc[f"elbow_{s}"] = bends[names.index(f"{s}_Elbow")][0]
            sc[f"knee_{s}"] = bends[names.index(f"{s}_Knee")][0]
            sc[f"hip_{s}"] = bends[names.index(f"{s}_Hip")][0]
        sp_amount, sp_k, _ = bends[names.index("Spine2")]
        sc["bend_fwd"] = sp_amount * (sp_k @ np.array([0.0, -1.0, 0.0]))  # forward (+) / back (−)
        feats["scalars"] = sc
        return feats

    # ------------------------------------------------------------ main
    def displacements(self, rotmats: np.ndarray, lag: np.ndarray | None = None, dtype=np.float32,
                      return_coverage: bool = False):
        """Displacements (B, V, 3) metres, rest frame, for local rotations (B, 24, 3, 3)
        (body frame). ``lag``: optional (B, 24, 3) per-joint lag vectors in the posed frame
        (metres), see :meth:`sequence`. With ``return_coverage`` also the upper and lower
        coverages (B, V) in 0..1: ``(displacements, cov_upper, cov_lower)``."""
        rotmats = np.asarray(rotmats, dtype=np.float64)
        if rotmats.ndim == 3:
            rotmats = rotmats[None]
        g = self.g
        B = rotmats.shape[0]
        F = self._pose_features(rotmats)
        fold, bent, keep, contact = self._bend_effects(F)
        V_u, V_l, gperp = self._gravity(F, lag)
        gp = np.linalg.norm(gperp, axis=-1)  # the hanging tube stands off below, rests on top
        V_u, cov_u, edge_u, gap_u = self._upper(F, V_u, gp, fold, keep, contact)
        V_l, cov_l, edge_l, band, gap_l = self._lower(F, V_l, gp, fold, keep, contact)

        c = self.clearance
        D_u = np.minimum(1.0, 2 * cov_u) * c + cov_u * gap_u
        D_l = np.minimum(1.0, 2 * cov_l) * c + cov_l * gap_l
        D = np.maximum(D_u, D_l + 0.003 * cov_u * cov_l)  # the shirt goes over the trousers
        # ---------------- tangential: sag, sliding, pulled hems (and lag)
        slide_ok = keep * contact * np.clip(1.0 - 2.5 * bent, 0.0, 1.0) * (1.0 - g.crotch)[None]
        tu = _tangent(V_u, g.Ns) * (slide_ok * np.clip(edge_u, 0, 1))[..., None]
        tl = _tangent(V_l, g.Ns) * (slide_ok * band * np.clip(edge_l, 0, 1))[..., None]
        # the shirt is always the outer layer: where it covers, its sliding shows
        Tg = cov_u[..., None] * tu + ((1 - cov_u) * cov_l)[..., None] * tl
        d = self._offset(D, Tg, np.minimum(1.0, 2 * np.maximum(cov_u, cov_l)) * c)
        out = np.zeros((B, g.n_vertices, 3), dtype=dtype)
        out[:, g.idx] = d
        if return_coverage:
            cu = np.zeros((B, g.n_vertices))
            cl = np.zeros((B, g.n_vertices))
            cu[:, g.idx] = cov_u
            cl[:, g.idx] = cov_l
            return out, cu, cl
        return out

    def _offset(self, D: np.ndarray, Tg: np.ndarray, need: np.ndarray) -> np.ndarray:
        """Candidate displacements (B, n, 3) metres from the normal offsets ``D`` (B, n) along
        the smoothed normals and the tangential shifts ``Tg`` (B, n, 3), with the tangential
        part limited and, along the true vertex normal, at least ``need`` (B, n) metres."""
        g, c = self.g, self.clearance
        tn = np.linalg.norm(Tg, axis=-1, keepdims=True)
        # at most TANGENT_RATIO × the normal part, TANGENT_MAX, and what the local concavity
        # allows (sliding t sinks the cloth by κ t²/2: keep the clearance)
        lim = np.minimum(TANGENT_RATIO * D, TANGENT_MAX)
        lim = np.minimum(lim, np.sqrt(2.0 * np.maximum(D - c, 0.0) / np.maximum(g.concave, 1e-6)[None]))
        Tg = Tg * np.minimum(1.0, lim[..., None] / np.maximum(tn, 1e-12))
        d = D[..., None] * g.Ns[None] + Tg  # cloth is offset along smoothed normals (it bridges pits and creases)
        # guarantees along the true vertex normal (it differs from the smoothed one in pits and
        # creases): the clearance (the cloth is lifted out of the crease) and TANGENT_MAX
        Nt = g.N[None]
        nt = np.einsum("bni,ni->bn", d, g.N)
        tv = d - nt[..., None] * Nt
        tvn = np.linalg.norm(tv, axis=-1)
        tv = tv * np.minimum(1.0, TANGENT_MAX / np.maximum(tvn, 1e-12))[..., None]
        return np.maximum(nt, need)[..., None] * Nt + tv

    def _bend_effects(self, F: dict):
        """Pose-dependent folds and stretch, per bending joint, and contact: (fold (B, n) fold
        height per unit fold amplitude, bent (B, n) how bent the nearest joint is (no sliding
        across a crease), keep (B, n) the share of the gap a stretched side keeps, contact (B, n)
        1 − how squeezed the cloth is in a crease or between arm and torso)."""
        g, st, p = self.g, self.style, self.p
        B, n = F["grest"].shape[:2]
        sc = F["scalars"]
        fold = np.zeros((B, n))
        stretch = np.zeros((B, n))
        squeeze = np.zeros((B, n))
        bent = np.zeros((B, n))  # how bent the nearest joint is (no sliding across a crease)
        fphase = FOLD_PHASES[st.outfit]
        lam_f = p["fold_wavelength"]
        for bi, (bd, (amount, k, tw)) in enumerate(zip(g.bends, F["bends"])):
            sel = bd["sel"]
            cin = np.clip(np.einsum("si,bi->bs", bd["rho"], k), 0.0, 1.0)
            cout = np.clip(-np.einsum("si,bi->bs", bd["rho"], k), 0.0, 1.0)
            env = bd["env"][None]
            a = np.clip(2.0 * amount[:, None], 0.0, 1.0)  # 1 − cos φ: 1 at a right angle
            ripple = 0.5 + 0.5 * np.cos(2 * np.pi * bd["t"] / lam_f + fphase[bi] + 1.0 * bd["theta"])
            if bd["contact"] is None:  # shoulder: folds at the front and back of the armpit
                where = 4.0 * cin * (1.0 - cin)
            else:
                phi0, dphi, p_core = bd["contact"]
                phi = np.arccos(np.clip(1.0 - 2.0 * amount, -1.0, 1.0))[:, None]
                sq = smoothstep((phi - phi0) / dphi)
                # deep in the bend the two sides touch: the cloth there is squeezed flat and
                # the bunching moves to the flanks
                core = np.clip(2.0 * env ** p_core, 0, 1) * cin ** 2  # the crease itself
                squeeze[:, sel] = np.maximum(squeeze[:, sel], sq * core)
                where = cin ** 0.8 * (1.0 - 0.9 * sq * core)
            f = a * env * where * (0.3 + 0.7 * ripple[None])
            if bd["name"] == "Spine2":
                # twist: diagonal folds around the waist
                twa = np.clip(np.abs(tw) / 0.8, 0, 1)[:, None]
                diag = 0.5 + 0.5 * np.cos(2 * np.pi * (bd["t"][None] + np.sign(tw)[:, None] * 0.08 * bd["theta"][None])
                                          / lam_f + fphase[bi])
                f = f + 0.8 * twa * env * diag
            fold[:, sel] += f
            w_bent = 0.5 if bd["name"] == "Spine2" else 1.0
            bent[:, sel] = np.maximum(bent[:, sel], w_bent * np.sqrt(a) * env * np.sqrt(cin))
            stretch[:, sel] = np.maximum(stretch[:, sel], p["stretch"] * np.sqrt(a) * env * cout)

        # arms hanging close to the torso: the inner arm and the torso side are in contact
        for s in "LR":
            close = smoothstep((0.7 - sc[f"arm_out_{s}"]) / 0.35)
            squeeze = np.maximum(squeeze, close[:, None] * g.armpit[s][None])
        keep = np.clip(1.0 - stretch, 0.15, 1.0)
        contact = 1.0 - squeeze
        return fold, bent, keep, contact

    def _gravity(self, F: dict, lag: np.ndarray | None):
        """Gravity in the rest frame: the hanging and sliding shifts of the upper and lower
        garments (B, n, 3) metres (plus the lag, if any) and g⊥ (B, n, 3), gravity across each
        vertex's tube axis (unit gravity)."""
        g = self.g
        grest = F["grest"]  # (B, n, 3)
        ax = g.axis[None]
        g_ax = np.einsum("bni,ni->bn", grest, g.axis)
        gperp = grest - g_ax[..., None] * ax
        # along the tube, towards where gravity pulls, relative to the rest pose (sliding is
        # invisible on its own: the rest shape carries none)
        slide_dir = (g_ax - (g.axis @ GRAVITY)[None])[..., None] * ax
        # the loose cloth tube hangs: it rests on the top of the limb (or torso) and stands off
        # below, i.e. it is translated by sag · g⊥ (normal part + tangential part)
        V_u = self.sag_u[None, :, None] * gperp + self.slide_u[None, :, None] * slide_dir
        V_l = self.sag_l[None, :, None] * gperp + self.slide_l[None, :, None] * slide_dir
        if lag is not None:
            lr = np.einsum("bjki,bjk->bji", F["G"], lag)  # to each joint's rest frame
            lv = np.einsum("nj,bji->bni", g.W, lr)
            V_u = V_u + lv * np.clip((self.sag_u + self.drape_u) / 0.01, 0, 1)[None, :, None]
            V_l = V_l + lv * np.clip((self.sag_l + self.drape_l) / 0.01, 0, 1)[None, :, None]
        return V_u, V_l, gperp

    def _upper(self, F: dict, V_u: np.ndarray, gp: np.ndarray, fold: np.ndarray, keep: np.ndarray,
               contact: np.ndarray):
        """The upper garment (shirt and sleeves) for the gravity shift ``V_u`` (B, n, 3) and the
        bend effects: (V_u (B, n, 3) metres with the pulled hems and the twist, coverage (B, n)
        0..1, edge (B, n) the sliding fade inside its edges, normal gap (B, n) metres)."""
        g, p = self.g, self.p
        sc = F["scalars"]
        # only the hanging changes the gap; everything added to V below slides along the surface
        vn_u = np.einsum("bni,ni->bn", V_u, g.Ns)
        ride, shirt_hem, raise_, side_w, back = self._shirt_ride(sc)
        V_u, pull, taut, gather = self._shirt_pulls(F, V_u, ride, raise_, side_w, back)
        edge_u, cov_u, lip_u = self._shirt_cover(sc, shirt_hem)
        V_u, edge_u, cov_u, lip_u, bunch_u = self._sleeves(sc, raise_, V_u, edge_u, cov_u, lip_u)
        cov_u = np.clip(cov_u, 0, 1)
        cov_u[cov_u < 1e-3] = 0.0  # skin stays exactly bare (membership blends leave crumbs)
        x_u = (self.ease_u + self.drape_u * pull + self.sag_u * gp + self.wr_u + vn_u) * keep * taut \
            + p["fold_u"] * (fold + 0.3 * gather) + bunch_u + lip_u
        # hems are bands: the cloth comes in towards them (HEM_TIGHT of the gap at the edge)
        hem_band_u = HEM_TIGHT + (1 - HEM_TIGHT) * np.clip(edge_u, 0, 1)
        gap_u = np.minimum(soft_relu(x_u, 0.0015) * contact * hem_band_u, self.cap[None])
        return V_u, cov_u, edge_u, gap_u

    def _shirt_ride(self, sc: dict):
        """How far the shirt hem rides up with the pose: (ride (B, n) metres relative to the
        rest pose, hem height (B, n) metres, per side how raised the arm is (B, 1) 0..1 and its
        side weight (n,), back (1, n) 0..1 how much a vertex is on the back)."""
        g, st, p = self.g, self.style, self.p
        xs = g.x
        side_w = {"L": smoothstep(xs / 0.12 + 0.5), "R": smoothstep(-xs / 0.12 + 0.5)}
        raise_ = {s: smoothstep((sc[f"arm_up_{s}"] + 0.7) / 1.6)[:, None] for s in "LR"}  # 0 hanging, 1 overhead
        # each raised arm lifts the hem, most on its own side (the two combine as a soft "or")
        lift_L = raise_["L"] * (0.6 + 0.4 * side_w["L"][None])
        lift_R = raise_["R"] * (0.6 + 0.4 * side_w["R"][None])
        r0 = smoothstep(0.7 / 1.6)  # the rest (T-) pose already lifts the hem this much
        lift0_L, lift0_R = r0 * (0.6 + 0.4 * side_w["L"]), r0 * (0.6 + 0.4 * side_w["R"])
        ride = p["hem_ride"] * ((lift_L + lift_R - lift_L * lift_R) - (lift0_L + lift0_R - lift0_L * lift0_R)[None])
        back = np.clip(-np.cos(g.torso.theta), 0, 1)[None]
        bf = np.clip(2.0 * sc["bend_fwd"], 0, 1)[:, None]  # 1 at a 90° forward bend
        hipf = np.clip(sc["hip_L"] + sc["hip_R"], 0, 1)[:, None]  # both hips at 90°: 1
        ride += (p["back_ride"] * bf + 0.02 * hipf) * back * (1.2 - 0.4 * st.stiffness)
        shirt_hem = p["shirt_hem"] + ride - 0.02 * bf * (1 - back) * (1 - st.stiffness)
        shirt_hem = np.maximum(shirt_hem, g.z_crotch + 0.03)  # a shirt, not a body suit
        return ride, shirt_hem, raise_, side_w, back

    def _shirt_pulls(self, F: dict, V_u: np.ndarray, ride: np.ndarray, raise_: dict, side_w: dict,
                     back: np.ndarray):
        """The shirt lifted with its hem and turned with the chest, and pulled by the arms:
        (V_u (B, n, 3) metres, pull (B, n) share of the drape left over chest and belly, taut
        (B, n) share of the gap left on the back, gather (B, n) chest folds of reaching arms)."""
        g, p = self.g, self.p
        sc = F["scalars"]
        arms = np.clip(g.arms, 0, 1)
        # the lower shirt slides up with its hem (nothing at the chest)
        z_top = g.z_shoulder - 0.05
        w_lift = np.clip((z_top - g.z) / max(z_top - p["shirt_hem"], 0.05), 0, 1)[None] ** 0.7
        up = np.array([0.0, 0.0, 1.0])
        V_u = V_u + ((1 - arms)[None] * w_lift * ride)[..., None] * up
        # the shirt hangs from the shoulders: twisting the torso, its lower part turns with the
        # chest rather than with the waist under it
        dtw = p["follow"] * (F["twist_chest"][:, None] - F["twist_local"])
        around = np.cross(up, g.P - np.array([0.0, g.torso_y, 0.0]))
        around[:, 2] = 0.0
        V_u = V_u + (dtw * ((1 - arms) * g.shirt_follow)[None])[..., None] * around[None]
        # raised arms pull the shirt taut over the chest and belly
        pull = 1.0 - 0.45 * (raise_["L"] * side_w["L"][None] + raise_["R"] * side_w["R"][None]) * (1 - arms)[None]
        # arms forward (reaching, pushing): the back is pulled taut across the shoulder blades,
        # a few soft diagonal folds run from the armpits across the front of the chest
        reach = sum(np.clip(sc[f"arm_fwd_{s}"], 0, 1)[:, None] * (0.5 + 0.5 * side_w[s][None]) for s in "LR")
        reach = np.clip(reach, 0, 1) * g.upper_torso[None]
        taut = 1.0 - 0.6 * reach * back
        front = np.clip(np.cos(g.torso.theta), 0, 1)[None]
        gather = reach * front * (0.5 + 0.5 * np.cos(2 * np.pi * (g.z + 0.7 * np.abs(g.x)) / 0.11))[None]
        return V_u, pull, taut, gather

    def _shirt_cover(self, sc: dict, shirt_hem: np.ndarray):
        """The torso part of the upper garment between its hem ``shirt_hem`` (B, n) metres and
        the neckline: (edge (B, n) the sliding fade inside the hem and neckline, coverage (B, n),
        lip (B, n) metres)."""
        g, p = self.g, self.p
        arms = np.clip(g.arms, 0, 1)
        d_hem = g.z[None] - shirt_hem
        neck_r = p["neck"] + p["scoop"] * np.clip(np.cos(g.neck_theta), 0, 1) ** 2
        d_neck = (g.neck_dist - neck_r)[None]
        # near an edge of a garment its sliding fades out (the cloth next to it, of the other
        # garment or skin, does not slide with it: no sheared strips of triangles at the hems)
        edge_u = (1 - arms)[None] * smoothstep(d_hem / EDGE_FADE) * smoothstep(d_neck / EDGE_FADE)
        cov_t = _cover(d_hem, HEM_WIDTH) * _cover(d_neck, 0.015)
        lip_u = _lip(d_hem, p["lip"]) + _lip(d_neck, p["lip"] * 0.8, at=0.006)
        # a long shirt over a flexed hip lies on the lap instead of wrapping the thigh
        off_thigh = 1.0 - sum(g.a_leg[s][None] * smoothstep((2 * sc[f"hip_{s}"][:, None] - 0.15) / 0.6) for s in "LR")
        cov_u = (1 - arms)[None] * cov_t * np.clip(off_thigh, 0, 1)
        lip_u = (1 - arms)[None] * lip_u
        return edge_u, cov_u, lip_u

    def _sleeves(self, sc: dict, raise_: dict, V_u, edge_u, cov_u, lip_u):
        """Both sleeves added to the shirt's shift ``V_u`` (B, n, 3), edge fade, coverage and lip
        (B, n): their hems slide with gravity and retract over a bent elbow or a raised arm,
        pulling the cloth back with them; a long sleeve bunches above a cuff it slid onto.
        Returns (V_u, edge_u, cov_u, lip_u, bunch (B, n) metres)."""
        g, st, p = self.g, self.style, self.p
        bunch_u = np.zeros(cov_u.shape)
        for s in "LR":
            L1, L2 = g.arm_len[s]
            a = g.arm[s]
            g_sl = sc[f"g_fore_{s}"] if st.long_sleeves else sc[f"g_arm_{s}"]
            slide = np.clip(p["slide_sleeve"] * g_sl, -TANGENT_MAX, TANGENT_MAX)  # + towards the hand
            r_el = p["cuff_retract"] * np.clip(2 * sc[f"elbow_{s}"], 0, 1)  # over the bent elbow
            r_up = (0.02 if st.long_sleeves else 0.0) * raise_[s][:, 0]  # with the shoulder
            retract = r_el + r_up
            hem = np.minimum(p["sleeve_hem"] + slide - retract, L1 + L2 - 0.008)
            d_sl = hem[:, None] - a.s[None]
            edge_u = edge_u + g.a_arm[s][None] * smoothstep(d_sl / EDGE_FADE)
            cov_u = cov_u + g.a_arm[s][None] * _cover(d_sl, HEM_WIDTH)
            lip_u = lip_u + g.a_arm[s][None] * _lip(d_sl, p["lip"])
            # the cloth pulled back with a retracting cuff, and bunched above a cuff it slid onto
            w_el = smoothstep((a.s - (L1 - 0.12)) / 0.12)[None]  # all of the forearm, less above the elbow
            w_up = np.clip(a.s / L1, 0, 1)[None]
            pulled = g.a_arm[s][None] * (w_el * r_el[:, None] + w_up * r_up[:, None])
            V_u = V_u - pulled[..., None] * g.axis[None]
            if st.long_sleeves:
                near = np.exp(-((d_sl - 0.05) / 0.04) ** 2)
                rings = 0.5 + 0.5 * np.cos(2 * np.pi * a.s / 0.035 + 2 * a.theta)[None]
                bunch_u += g.a_arm[s][None] * near * rings * np.clip(slide + 0.01, 0, None)[:, None] * 0.3
        return V_u, edge_u, cov_u, lip_u, bunch_u

    def _lower(self, F: dict, V_l: np.ndarray, gp: np.ndarray, fold: np.ndarray, keep: np.ndarray,
               contact: np.ndarray):
        """The lower garment (waist and legs) for the gravity shift ``V_l`` (B, n, 3) and the
        bend effects: (V_l (B, n, 3) metres with the pulled legs, coverage (B, n) 0..1, edge
        (B, n) the sliding fade inside its hems, band (B, n) 1 below the waistband, normal gap
        (B, n) metres)."""
        g, p = self.g, self.p
        sc = F["scalars"]
        B = V_l.shape[0]
        legs = np.clip(g.legs, 0, 1)
        vn_l = np.einsum("bni,ni->bn", V_l, g.Ns)
        d_waist = (p["waist"] - g.z)[None]
        cov_l = np.clip(1 - legs, 0, 1)[None] * _cover(d_waist, 0.015) * np.ones((B, 1))
        band = _cover(d_waist - 0.035, 0.02)  # 1 below the waistband
        lip_l = 0.0015 * (1 - band) * np.ones((B, 1)) * (1 - legs)[None]
        edge_l = np.clip(1 - legs, 0, 1)[None] * np.ones((B, 1))
        V_l, edge_l, cov_l, lip_l, bunch_l = self._trouser_legs(sc, d_waist, V_l, edge_l, cov_l, lip_l)
        cov_l = np.clip(cov_l, 0, 1)
        cov_l[cov_l < 1e-3] = 0.0
        hem_band_l = HEM_TIGHT + (1 - HEM_TIGHT) * np.clip(edge_l, 0, 1)
        ease_l = self.ease_l[None] * band + 0.0005 * (1 - band)  # the waistband is tight
        x_l = (ease_l + (self.drape_l + self.wr_l + self.sag_l * gp + vn_l) * band) * keep \
            + p["fold_l"] * fold * band + bunch_l + lip_l
        gap_l = np.minimum(soft_relu(x_l, 0.0015) * contact * hem_band_l, self.cap[None])
        return V_l, cov_l, edge_l, band, gap_l

    def _trouser_legs(self, sc: dict, d_waist: np.ndarray, V_l, edge_l, cov_l, lip_l):
        """Both legs added to the lower garment's shift ``V_l`` (B, n, 3), edge fade, coverage
        and lip (B, n) (``d_waist`` (1, n) metres below the waist): knee and hip flexion pull
        the hems up with the cloth of shin and thigh; standing, long trousers break over the
        foot. Returns (V_l, edge_l, cov_l, lip_l, bunch (B, n) metres)."""
        g, st, p = self.g, self.style, self.p
        bunch_l = np.zeros(cov_l.shape)
        for s in "LR":
            lg = g.leg[s]
            l1 = g.leg_len[s][0]
            r_kn = p["knee_ride"] * np.clip(2 * sc[f"knee_{s}"], 0, 1)  # pulled over the knee
            r_hp = p["hip_ride"] * np.clip(2 * sc[f"hip_{s}"], 0, 1)  # and over the seat
            cap = p["ride_cap"] * p["leg_hem"] / np.maximum(r_kn + r_hp, 1e-9)
            r_kn, r_hp = r_kn * np.minimum(1.0, cap), r_hp * np.minimum(1.0, cap)
            ride_l = r_kn + r_hp
            hem = p["leg_hem"] - ride_l
            d_lg = hem[:, None] - lg.s[None]
            edge_l = edge_l + g.a_leg[s][None] * smoothstep(d_lg / EDGE_FADE)
            cov_l = cov_l + g.a_leg[s][None] * _cover(d_lg, HEM_WIDTH) * _cover(d_waist, 0.015)
            lip_l = lip_l + g.a_leg[s][None] * _lip(d_lg, p["lip"])
            w_kn = smoothstep((lg.s - (l1 - 0.18)) / 0.18)[None]  # the whole shin, less up the thigh
            w_hp = np.clip(lg.s / l1, 0, 1)[None]
            pulled = g.a_leg[s][None] * (w_kn * r_kn[:, None] + w_hp * r_hp[:, None])
            V_l = V_l - pulled[..., None] * g.axis[None]
            if st.long_legs:  # standing, long trousers break over the foot; pulled up, they don't
                near = np.exp(-((d_lg - 0.06) / 0.05) ** 2)
                rings = 0.5 + 0.5 * np.cos(2 * np.pi * lg.s / 0.045 + 2 * lg.theta)[None]
                amount = p["slide_leg"] * np.clip(1.0 - 2.5 * ride_l / 0.1, 0, 1)
                bunch_l += g.a_leg[s][None] * near * rings * amount[:, None]
        return V_l, edge_l, cov_l, lip_l, bunch_l

    def coverage(self, rotmats: np.ndarray | None = None) -> np.ndarray:
        """(B, V) garment masks (coverage ≥ 0.5 by either garment) for poses (default: rest)."""
        R = np.tile(np.eye(3), (1, 24, 1, 1)) if rotmats is None else rotmats
        _, cu, cl = self.displacements(R, return_coverage=True)
        return np.maximum(cu, cl) >= 0.5

    def sequence(self, rotmats: np.ndarray, fps: float = 30.0, dtype=np.float32) -> np.ndarray:
        """Displacements (T, V, 3) for a motion. With ``style.swing`` > 0 the cloth also lags:
        each bone's posed velocity is low-pass filtered (time constant 0.15 s) and the cloth
        trails it by ``swing`` seconds (at most 6 mm), scaled by how loose the cloth is there.
        Off by default: the network sees only the pose of the current frame."""
        rotmats = np.asarray(rotmats, dtype=np.float64)
        if self.style.swing <= 0:
            return self.displacements(rotmats, dtype=dtype)
        T = len(rotmats)
        body = self.g.body
        Gf = forward_kinematics(body.joints, body.parents, rotmats)
        jp = np.einsum("tjik,jk->tji", Gf[..., :3, :3], body.joints) + Gf[..., :3, 3]
        child = np.arange(24)
        for j in range(23, 0, -1):
            child[body.parents[j]] = j
        mid = 0.5 * (jp + jp[:, child])
        vel = np.zeros_like(mid)
        if T > 1:
            vel[1:] = (mid[1:] - mid[:-1]) * fps
            vel[0] = vel[1]
        lag = -self.style.swing * lowpass(vel, 0.15, fps)
        norm = np.linalg.norm(lag, axis=-1, keepdims=True)
        lag = lag * np.minimum(1.0, 0.006 / np.maximum(norm, 1e-12))
        return self.displacements(rotmats, lag=lag, dtype=dtype)


class GarmentModel:
    """Garments for one body: ``GarmentModel(body).instance(style)``."""

    def __init__(self, body: Body, clearance: float = CLEARANCE):
        self.body = body
        self.geom = body_geometry(body)
        self.clearance = clearance

    def sample_style(self, rng: np.random.Generator, outfit: int) -> GarmentStyle:
        return sample_style(rng, outfit, self.geom)

    def instance(self, style: GarmentStyle) -> GarmentInstance:
        return GarmentInstance(self.geom, style, self.clearance)
