"""Dressing a mesh of another topology: a one-off fit of the bundle's body to the target in the
rest pose, then per frame the bundle's displacements carried over (numpy only).

Fit (:func:`fit_correspondence`):

1. a similarity (scale, rotation, translation) taking the bundle's joints onto the target
   skeleton's joints (so target meshes in other units or up axes work);
2. per bone, an affine map about the joint: the rotation that lays the bundle bone along the
   target bone, a stretch along the bone by the length ratio and a scale across it by the
   girth ratio (mean distance of the bone's skin to the bone axis, target over bundle); the
   bundle body is deformed by blending these maps with its skinning weights, so arm length,
   height and girth follow the target;
3. the aligned body is registered onto the target's surface in two steps, reaching breasts,
   belly, back and thighs the bones cannot tell: first the body's linear shape space, where its
   asset has one (:func:`fit_shape`: a few directions of anny's phenotype space stored in
   ``body.npz``, fitted by regularised least squares), then a smooth non-rigid ICP, stiff to
   supple (:func:`register_body`), for what remains;
4. every target vertex gets its closest point on that registered body (triangle + barycentric
   weights) and the local frame change there: the blended linear map of the bones (rotation and
   scale), turned so that the bundle body's normal arrives along the registered surface's, with
   the normal component of its output made the bundle's (:func:`_outward_preserving`: what
   points out of the bundle body points out of the target); it carries a displacement decoded on
   the bundle's own body onto the target.

Vertices without a good correspondence get zero displacement: farther than ``max_distance``
from the registered body, normals more than ``max_normal_angle`` apart, or where the bundle
body never wears clothing (hands, head, feet). ``Fit.info["regions"]`` says per body region how
many are bare and why.

Per frame (:meth:`Fit.transfer`): ``d_target = M · Σ_k w_k d_bundle[tri_k]`` on valid vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .body import SMPL_JOINT_NAMES, SMPL_PARENTS, Body
from .geometry import closest_points_on_mesh, knn, mesh_edges, vertex_normals
from .pose import similarity_fit
from .rotations import rotation_between
from .errors import CapeError

#: joints whose skin the bundle never dresses (a target vertex landing there gets no clothing)
NO_CLOTHING = ("Head", "L_Hand", "R_Hand", "L_Foot", "R_Foot", "L_Wrist", "R_Wrist")
#: the child that defines each joint's bone direction (the chain a limb or the spine follows)
CHAIN_CHILD = {
    "Pelvis": "Spine1", "L_Hip": "L_Knee", "R_Hip": "R_Knee", "Spine1": "Spine2", "L_Knee": "L_Ankle",
    "R_Knee": "R_Ankle", "Spine2": "Spine3", "L_Ankle": "L_Foot", "R_Ankle": "R_Foot", "Spine3": "Neck",
    "Neck": "Head", "L_Collar": "L_Shoulder", "R_Collar": "R_Shoulder", "L_Shoulder": "L_Elbow",
    "R_Shoulder": "R_Elbow", "L_Elbow": "L_Wrist", "R_Elbow": "R_Wrist", "L_Wrist": "L_Hand", "R_Wrist": "R_Hand",
}


class FitError(CapeError):
    """The target cannot be fitted; the message says why."""


#: a fit that reaches fewer of the target's vertices than this is refused (it would dress nothing)
MIN_VALID_FRACTION = 0.05


@dataclass
class Fit:
    """Correspondence of a target mesh (Vt vertices) to a bundle body (V vertices)."""

    tri: np.ndarray  # (Vt,) int64 triangle of the bundle body
    bary: np.ndarray  # (Vt, 3) float32 barycentric weights
    M: np.ndarray  # (Vt, 3, 3) float32 bundle-frame displacement -> target mesh displacement
    valid: np.ndarray  # (Vt,) bool
    topology_hash: str  # of the bundle body the fit refers to
    info: dict = field(default_factory=dict)

    def transfer(self, offsets: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(B, V, 3) bundle displacements (metres, bundle frame) → (B, Vt, 3) target mesh units."""
        tv = np.asarray(faces)[self.tri]  # (Vt, 3)
        d = np.einsum("vk,bvkd->bvd", self.bary, np.asarray(offsets)[:, tv])
        out = np.einsum("vij,bvj->bvi", self.M, d)
        out[:, ~self.valid] = 0.0
        return out.astype(np.float32)

    def interpolate(self, field: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(V, ...) per-vertex values on the bundle body → (Vt, ...) on the target (0 where the
        fit is not valid)."""
        tv = np.asarray(faces)[self.tri]
        out = np.einsum("vk,vk...->v...", self.bary, np.asarray(field)[tv])
        out[~self.valid] = 0
        return out

    def arrays(self) -> dict:
        return {"tri": self.tri.astype(np.int32), "bary": self.bary.astype(np.float32),
                "M": self.M.astype(np.float32).reshape(-1, 9), "valid": self.valid}

    @classmethod
    def from_arrays(cls, d: dict, topology_hash: str, info: dict | None = None) -> "Fit":
        return cls(np.asarray(d["tri"], np.int64), np.asarray(d["bary"], np.float32),
                   np.asarray(d["M"], np.float32).reshape(-1, 3, 3), np.asarray(d["valid"], bool), topology_hash, info or {})


def _bone_frames(joints: dict[str, np.ndarray], names):
    out = {}
    for j in names:
        c = CHAIN_CHILD.get(j)
        if c in joints and j in joints:
            out[j] = joints[c] - joints[j]
    return out


def align_body(body: Body, target_joints: dict[str, np.ndarray], target_vertices: np.ndarray | None = None,
               target_weights: np.ndarray | None = None, target_joint_order: list[str] | None = None):
    """Deform the bundle body onto the target skeleton.

    Args:
        target_joints: SMPL joint name → (3,) rest position in target mesh coordinates; the
            more of the 24 the better (at least the 14 conditioning joints and Pelvis).
        target_vertices, target_weights: optional target mesh (Vt, 3) and its skinning weights
            (Vt, Jt) over ``target_joint_order`` (SMPL names) to measure girth per bone.
    Returns:
        (aligned vertices (V, 3) in target coordinates, per-vertex linear maps (V, 3, 3) that take
        bundle-frame vectors to target vectors, the global similarity (s, R, t)).
    """
    names = [n for n in SMPL_JOINT_NAMES if n in target_joints]
    if len(names) < 8:
        raise FitError(f"only {len(names)} joints of the target are mapped; the fit needs the skeleton (at least the 15 of the bone map)")
    jidx = [SMPL_JOINT_NAMES.index(n) for n in names]
    src = body.joints[jidx]
    dst = np.stack([np.asarray(target_joints[n], np.float64) for n in names])
    s, R, t = similarity_fit(src, dst)
    if not np.isfinite(s) or s <= 0:
        raise FitError("the target skeleton is degenerate (joints coincide)")
    J0 = {n: s * R @ body.joints[SMPL_JOINT_NAMES.index(n)] + t for n in SMPL_JOINT_NAMES}
    V0 = body.vertices @ (s * R).T + t
    Jt = {n: np.asarray(target_joints[n], np.float64) for n in names}
    b0, bt = _bone_frames(J0, SMPL_JOINT_NAMES), _bone_frames(Jt, names)
    # girth ratios per bone from the skin each bone dominates
    girth = {}
    if target_vertices is not None and target_weights is not None and target_joint_order is not None:
        Wt = np.asarray(target_weights)
        for j in b0:
            if j not in bt or j not in target_joint_order:
                continue
            mb = body.weights[:, SMPL_JOINT_NAMES.index(j)] > 0.6
            mt = Wt[:, target_joint_order.index(j)] > 0.6
            if mb.sum() < 10 or mt.sum() < 10:
                continue

            def radius(P, a, d):
                d = d / np.linalg.norm(d)
                r = (P - a) - np.outer((P - a) @ d, d)
                return np.linalg.norm(r, axis=1).mean()
            rb = radius(V0[mb], J0[j], b0[j])
            rt = radius(np.asarray(target_vertices)[mt], Jt[j], bt[j])
            if rb > 1e-6:
                girth[j] = float(np.clip(rt / rb, 0.5, 2.0))
    maps = np.tile(np.eye(4), (24, 1, 1))
    lin = np.tile(np.eye(3), (24, 1, 1))
    for k, n in enumerate(SMPL_JOINT_NAMES):
        # a joint without its own bone (leaves) or unmapped: follow the parent
        src_bone = n if (n in b0 and n in bt) else None
        p = k
        while src_bone is None and SMPL_PARENTS[p] >= 0:
            p = SMPL_PARENTS[p]
            cand = SMPL_JOINT_NAMES[p]
            src_bone = cand if (cand in b0 and cand in bt) else None
        if src_bone is None:
            continue
        d0, dt = b0[src_bone], bt[src_bone]
        Rb = rotation_between(d0, dt)
        ratio = np.linalg.norm(dt) / max(np.linalg.norm(d0), 1e-9)
        g = girth.get(src_bone, ratio ** 0.5)
        u = d0 / np.linalg.norm(d0)
        S = g * np.eye(3) + (ratio - g) * np.outer(u, u)  # stretch along the bone, girth across
        A = Rb @ S
        a0 = J0[n]
        at = Jt.get(n, A @ (J0[n] - J0[src_bone]) + Jt[src_bone])
        maps[k, :3, :3] = A
        maps[k, :3, 3] = at - A @ a0
        lin[k] = A
    W = body.weights
    Vals = np.einsum("vj,jik,vk->vi", W, maps[:, :3, :3], V0) + W @ maps[:, :3, 3]
    Mv = np.einsum("vj,jik->vik", W, lin) @ (s * R)
    return Vals, Mv, (s, R, t)


#: the body regions a fit reports on, by the SMPL joints whose skin they are
REGIONS = {"torso": ("Pelvis", "Spine1", "Spine2", "Spine3"), "upper arms": ("L_Shoulder", "R_Shoulder"),
           "forearms": ("L_Elbow", "R_Elbow"), "thighs": ("L_Hip", "R_Hip"), "shins": ("L_Knee", "R_Knee")}


def _region_report(body, tri, bary, dist_m, valid, far, bent, bare) -> dict:
    """Per region of the target (each target vertex by the bundle joint whose skin it lands on):
    vertices, those left bare and why, and the residual distance (mm, bundle metres)."""
    owner = np.einsum("vk,vkj->vj", bary, body.weights[body.faces[tri]]).argmax(1)
    out = {}
    for name, joints in REGIONS.items():
        m = np.isin(owner, [SMPL_JOINT_NAMES.index(j) for j in joints])
        if not m.any():
            continue
        out[name] = {"vertices": int(m.sum()), "bare": int((m & ~valid).sum()), "too_far": int((m & far).sum()),
                     "normals_disagree": int((m & bent & ~far).sum()), "no_clothing_region": int((m & bare & ~far & ~bent).sum()),
                     "residual_mm": float(np.median(dist_m[m]) * 1000)}
    return out


def residual_line(info: dict) -> str:
    """One line of a fit's report (``Fit.info``) for the panel: how the body was registered and
    the median distance left per region, in millimetres of the bundle body."""
    how = " + ".join(w for w, on in (("shape space", info.get("shape_coefficients_mm")),
                                    ("smooth ICP", info.get("registered"))) if on) or "the bones alone"
    left = ", ".join(f"{r} {v['residual_mm']:.1f}" for r, v in info.get("regions", {}).items())
    return f"Registered by {how}; left: {left} mm" if left else f"Registered by {how}"


def _rotations_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the smallest rotations taking the directions ``a`` (N, 3) to ``b`` (N, 3)
    (Rodrigues); the identity where they are opposite or degenerate."""
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    v, c = np.cross(a, b), (a * b).sum(1)
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    f = np.where(c > -0.999, 1.0 / np.maximum(1.0 + c, 1e-3), 0.0)
    R = np.eye(3)[None] + K + (K @ K) * f[:, None, None]
    R[c <= -0.999] = np.eye(3)
    return R


def _outward_preserving(M: np.ndarray, nb: np.ndarray, nt: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the maps ``M`` with their output's normal component replaced: a displacement
    ``d`` (bundle frame) arrives with ``(M'd)·n_t = |Mᵀn_t| (d·n_b)``, its tangential part as ``M``
    gives it. So what points out of the bundle body (``d·n_b ≥ 0``, what Keep Outside leaves)
    points out of the target (``n_t``: the target's normal), whatever the stretch of ``M``.
    nb, nt: (N, 3) the bundle body's normal at the correspondence and the target's."""
    nb = nb / np.maximum(np.linalg.norm(nb, axis=1, keepdims=True), 1e-12)
    nt = nt / np.maximum(np.linalg.norm(nt, axis=1, keepdims=True), 1e-12)
    mt = np.einsum("vij,vi->vj", M, nt)  # Mᵀn_t: the covector of the output's normal component
    alpha = np.linalg.norm(mt, axis=1, keepdims=True)
    return M + nt[:, :, None] * (alpha * nb - mt)[:, None, :]


def _icp_samples(V: int, P: np.ndarray, P_faces: np.ndarray, cfg: dict, keep: np.ndarray | None):
    """The sizes ``cfg`` asks for of both registration steps: (handles (H,) the body vertices that
    pull, evenly strided, less ``keep``; the target vertices (N, 3) and normals (N, 3) they pull
    towards, evenly strided over the target's Vt vertices)."""
    handles = np.arange(0, V, max(1, V // cfg["handles"]))
    if keep is not None:
        handles = handles[~keep[handles]]
    sub = np.arange(0, len(P), max(1, len(P) // cfg["targets"]))
    return handles, np.asarray(P, np.float64)[sub], vertex_normals(P, np.asarray(P_faces))[sub]


def _icp_pairs(X: np.ndarray, faces: np.ndarray, handles: np.ndarray, Ps: np.ndarray, Pns: np.ndarray, cfg: dict,
               scale: float):
    """One ICP round's pairs: each handle of the body ``X`` (V, 3) and its nearest target vertex
    (q (H, 3), its normal n (H, 3)), and whether the pair pulls (ok (H,): nearer than
    ``max_distance`` × ``scale``, normals within ``min_cos``)."""
    nn, d2 = knn(X[handles], Ps, 1)
    q, n = Ps[nn[:, 0]], Pns[nn[:, 0]]
    Nx = vertex_normals(X, faces)[handles]
    ok = (np.sqrt(d2[:, 0]) < cfg["max_distance"] * scale) & ((Nx * n).sum(1) > cfg["min_cos"])
    return q, n, ok


#: the shape-space fit: ICP rounds, the assumed point-to-plane noise (metres of the bundle
#: body) against the coefficients' prior spread, and which pairs pull (as in the registration)
SHAPE_FIT = {"rounds": 8, "noise": 0.004, "handles": 3000, "targets": 6000, "max_distance": 0.08, "min_cos": 0.5}


def fit_shape(Va: np.ndarray, Mv: np.ndarray, body: Body, P: np.ndarray, P_faces: np.ndarray, scale: float = 1.0,
              keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fit the bundle body's linear shape space (``body.shape_directions``) to the target surface,
    after the skeleton alignment: the coefficients ``c`` (K,) minimise the point-to-plane distance
    of the body's vertices to their nearest target points plus a Gaussian prior on ``c`` (the
    spread ``body.shape_sd`` the directions had over the phenotypes they were made from), a few
    ICP rounds of one (K, K) solve each.

    Args:
        Va: (V, 3) the aligned bundle body (target units); Mv: (V, 3, 3) the alignment's per-vertex
            linear maps (bundle frame → target units), which carry the directions along.
        P, P_faces: the target mesh (Vt, 3), (Ft, 3); keep: (V,) bool vertices that do not pull.
    Returns:
        ((V, 3) the shaped body in target units, (K,) the coefficients in metres of the bundle body).
    """
    cfg = SHAPE_FIT
    D = np.einsum("vij,kvj->kvi", Mv, body.shape_directions)  # (K, V, 3) target units
    handles, Ps, Pns = _icp_samples(len(Va), P, P_faces, cfg, keep)
    prior = (cfg["noise"] / np.maximum(body.shape_sd, 1e-9)) ** 2  # noise² / sd², both bundle metres
    c = np.zeros(len(D))
    for _ in range(cfg["rounds"]):
        X = Va + np.einsum("k,kvd->vd", c, D)
        q, n, ok = _icp_pairs(X, body.faces, handles, Ps, Pns, cfg, scale)
        A = np.einsum("hd,khd->hk", n[ok], D[:, handles[ok]]) / scale  # per unit of c (bundle metres)
        b = ((q[ok] - Va[handles[ok]]) * n[ok]).sum(1) / scale
        c = np.linalg.solve(A.T @ A + np.diag(prior), A.T @ b)
    return Va + np.einsum("k,kvd->vd", c, D), c


#: the non-rigid registration's stiffness schedule (the weight of the membrane term against
#: the data term, from stiff to supple) and its sizes: body vertices that pull (handles),
#: target vertices they pull towards, smoothing iterations per stiffness
REGISTRATION = {"stiffness": (40.0, 16.0, 6.0, 2.5, 1.0), "handles": 2000, "targets": 5000, "smoothing": 120,
                "max_distance": 0.08, "min_cos": 0.5}


def register_body(Va: np.ndarray, faces: np.ndarray, P: np.ndarray, P_faces: np.ndarray, scale: float = 1.0,
                  keep: np.ndarray | None = None) -> np.ndarray:
    """Smooth non-rigid registration of the aligned bundle body onto the target surface (rest
    pose): a membrane-regularised ICP with a stiffness schedule (Amberg et al. 2007, in the
    simple form of Laplacian-smoothed point-to-plane steps).

    At each stiffness ``λ``, a subset of the body's vertices (the handles) finds its nearest
    target vertex and the point of that vertex's tangent plane below it; pairs farther than
    ``max_distance`` (× ``scale``, the target's units) or with normals more than 60° apart do
    not pull. The displacement field U of all body vertices then minimises
    ``Σ_handles |U − D|² + λ Σ_edges |U_i − U_j|²`` (Jacobi iterations, warm-started): the body
    slides onto breasts, belly or back the skeleton alignment cannot reach, and stays smooth.

    Args:
        Va: (V, 3) the aligned bundle body (target units); faces: (F, 3) its triangles.
        P, P_faces: the target mesh (Vt, 3), (Ft, 3).
        keep: (V,) bool vertices that never pull (where the target is not a body: hands, head).
    Returns:
        (V, 3) the registered body, target units.
    """
    cfg = REGISTRATION
    V = len(Va)
    e = mesh_edges(faces)
    i, j = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])  # both directions
    deg = np.bincount(i, minlength=V).astype(np.float64)
    handles, Ps, Pns = _icp_samples(V, P, P_faces, cfg, keep)
    U = np.zeros((V, 3))
    for lam in cfg["stiffness"]:
        X = Va + U
        q, n, ok = _icp_pairs(X, faces, handles, Ps, Pns, cfg, scale)
        Xh = X[handles]
        t = Xh - ((Xh - q) * n).sum(1)[:, None] * n  # onto the target's tangent plane
        w = np.zeros(V)
        D = np.zeros((V, 3))
        w[handles[ok]] = 1.0
        D[handles[ok]] = t[ok] - Va[handles[ok]]
        den = (w + lam * deg)[:, None]
        for _ in range(cfg["smoothing"]):
            nb = np.stack([np.bincount(i, weights=U[j, c], minlength=V) for c in range(3)], 1)
            U = (w[:, None] * D + lam * nb) / den
    return Va + U


def fit_correspondence(body: Body, topology_hash: str, target_vertices: np.ndarray, target_faces: np.ndarray,
                       target_joints: dict[str, np.ndarray], target_weights: np.ndarray | None = None,
                       target_joint_order: list[str] | None = None, max_distance: float = 0.03,
                       max_normal_angle: float = 60.0, register: bool = True, shape_space: bool = True) -> Fit:
    """Fit the bundle body to a target mesh in the rest pose; see the module docstring.

    Args:
        target_vertices: (Vt, 3) rest coordinates (mesh units); target_faces: (Ft, 3) triangles.
        target_joints: SMPL joint name → (3,) rest joint position, mesh units.
        max_distance: in metres of the bundle body (scaled into target units).
        shape_space: after the skeleton alignment, fit the body's linear shape space where it
            has one (:func:`fit_shape`).
        register: then register the body onto the target's surface (:func:`register_body`);
            the thresholds apply to the registered body.
    """
    P = np.asarray(target_vertices, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise FitError("target vertices must be finite (Vt, 3)")
    Va, Mv, (s, R, _) = align_body(body, target_joints, P, target_weights, target_joint_order)
    nc = [SMPL_JOINT_NAMES.index(n) for n in NO_CLOTHING]
    aligned, keep = Va, body.weights[:, nc].sum(1) > 0.5
    coeffs = None
    if shape_space and body.shape_directions is not None:
        Va, coeffs = fit_shape(Va, Mv, body, P, target_faces, scale=s, keep=keep)
    shaped = Va
    if register:
        Va = register_body(Va, body.faces, P, target_faces, scale=s, keep=keep)
    tri, bary, dist = closest_points_on_mesh(P, Va, body.faces)
    tv = body.faces[tri]
    M = np.einsum("vk,vkij->vij", bary, Mv[tv])
    nb = np.einsum("vk,vkd->vd", bary, body.normals[tv])  # the bundle body's normal there (bundle frame)
    n_at = np.einsum("vk,vkd->vd", bary, vertex_normals(Va, body.faces)[tv])  # the registered surface's normal
    if register or coeffs is not None:  # the local frame of the registered surface: the bones' map, turned
        # so that the bundle body's normal arrives along the registered surface's
        M = _rotations_between(np.einsum("vij,vj->vi", M, nb), n_at) @ M
    # validity: distance, normals, clothing-free regions
    Nt = vertex_normals(P, np.asarray(target_faces))
    M = _outward_preserving(M, nb, Nt)
    n_at /= np.maximum(np.linalg.norm(n_at, axis=1, keepdims=True), 1e-12)
    cos = (Nt * n_at).sum(1)
    far = dist > max_distance * s
    bent = cos < np.cos(np.radians(max_normal_angle))
    w_nc = np.einsum("vk,vk->v", bary, body.weights[tv][:, :, nc].sum(-1))
    bare = w_nc > 0.5
    valid = ~(far | bent | bare)
    if valid.mean() < MIN_VALID_FRACTION:
        raise FitError(f"the bundle's body fits only {int(valid.sum())} of the mesh's {len(P)} vertices "
                       f"({int(far.sum())} farther than {100 * max_distance * s:.1f} cm from it, {int((bent & ~far).sum())} "
                       f"facing another way, {int((bare & ~far & ~bent).sum())} on head, hands or feet): the mesh must be "
                       "a human body in its rest pose, rigged to the mapped bones")
    info = {"vertices": int(len(P)), "invalid": int((~valid).sum()), "too_far": int(far.sum()),
            "normals_disagree": int((bent & ~far).sum()), "no_clothing_region": int((bare & ~far & ~bent).sum()),
            "max_distance": float(max_distance * s), "max_normal_angle": float(max_normal_angle),
            "mean_distance": float(dist[valid].mean()) if valid.any() else float("nan"), "scale": float(s),
            "rotation": np.asarray(R).tolist(), "registered": bool(register),
            "shape_coefficients_mm": None if coeffs is None else [round(float(c) * 1000, 2) for c in coeffs],
            "shape_mean_move": float(np.linalg.norm(shaped - aligned, axis=1).mean() / s),
            "registration_mean_move": float(np.linalg.norm(Va - shaped, axis=1).mean() / s),
            "regions": _region_report(body, tri, bary, dist / s, valid, far, bent, bare)}
    return Fit(tri, bary.astype(np.float32), M.astype(np.float32), valid, topology_hash, info)
