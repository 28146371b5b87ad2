"""CoMA-style mesh hierarchy: down-sampling, up-sampling and graph Laplacians.

This is the sampling machinery of a graph-convolutional mesh network in the
style of CoMA (Ranjan et al., ECCV 2018, "Generating 3D faces using
Convolutional Mesh Autoencoders") and CAPE (Ma et al., CVPR 2020). It is
written from scratch with numpy and scipy only (no torch).

Level 0 is the input mesh. Each down-sampling keeps a *subset* of the
vertices of the level above, chosen by quadric-error (Garland & Heckbert 1997)
edge collapse where the surviving endpoint keeps its original position, so the
down-sampling operator is a plain row selection ``x[down[i]]``. Up-sampling
gives every vertex of the finer level the barycentric coordinates of its
closest point on the coarser mesh (3 non-negative weights summing to 1).

Units follow the input: if vertices are in metres, all distances and
positions here are in metres.

Run ``python -m capenet.mesh.hierarchy --bench`` to time the build on the
Anny body mesh.
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import math
import os
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from cape_addon.core.geometry import closest_point_barycentric

__all__ = [
    "decimate_qem",
    "barycentric_upsampling",
    "MeshHierarchy",
    "build_hierarchy",
    "cached_hierarchy",
    "cached_decimation",
    "DECIMATION_CACHE",
    "HIERARCHY_CACHE",
    "hierarchy_cache_key",
]

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), ".cache")
#: where the project's callers of :func:`cached_hierarchy` and :func:`cached_decimation` keep
#: their results (ignored folders of the repository)
HIERARCHY_CACHE = os.path.join(_CACHE, "hierarchy")
DECIMATION_CACHE = os.path.join(_CACHE, "decimation")

# Weight of the boundary constraint planes, relative to the face-area weight of
# ordinary face planes (a boundary plane of edge e gets weight
# BOUNDARY_WEIGHT * |e|^2, i.e. the same units as a face area).
BOUNDARY_WEIGHT = 100.0

# A collapse is rejected if any moved face's new normal makes an angle of 60
# degrees or more with its old normal (cosine <= MIN_NORMAL_COS), which also
# rejects flipped faces and collapses that would create zero-area faces.
MIN_NORMAL_COS = 0.5

# A collapse is also rejected if it would create a triangle of quality
# q = 4 sqrt(3) area / (sum of squared edge lengths) below MIN_QUALITY
# (q = 1 for an equilateral triangle; q = 0.2 is a sliver with a minimum angle
# of about 7 degrees)
# while the moved faces were all better than that. This guard is dropped if no
# valid collapse is left before the target is met.
MIN_QUALITY = 0.2


# --------------------------------------------------------------------------
# Quadrics
# --------------------------------------------------------------------------


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (cheaper than np.cross for small N)."""
    out = np.empty(u.shape, dtype=np.result_type(u, v))
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Un-normalised face normals (F, 3), length = 2 * area (m^2)."""
    v0 = vertices[faces[:, 0]]
    return _cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)


def _quality(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Triangle quality 4 sqrt(3) area / sum(l^2) in [0, 1] (1 = equilateral), (F,)."""
    p0, p1, p2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    l2 = ((p1 - p0) ** 2).sum(1) + ((p2 - p1) ** 2).sum(1) + ((p0 - p2) ** 2).sum(1)
    area2 = np.sqrt((normals ** 2).sum(1))  # = 2 * area
    with np.errstate(divide="ignore", invalid="ignore"):
        q = 2.0 * math.sqrt(3.0) * area2 / l2
    return np.nan_to_num(q, nan=0.0)


def _edges_of_faces(faces: np.ndarray) -> np.ndarray:
    """Directed half-edges (3F, 2) in face order: (f0,f1), (f1,f2), (f2,f0) per face."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def vertex_quadrics(vertices: np.ndarray, faces: np.ndarray,
                    boundary_weight: float = BOUNDARY_WEIGHT) -> np.ndarray:
    """Per-vertex error quadrics.

    Each face contributes ``area * p p^T`` with ``p = (n, -n.x0)`` its unit
    plane (area-weighted, so the error of a collapse is an area-weighted sum of
    squared plane distances, m^4). Every boundary edge (used by exactly one
    face) adds to both its endpoints the plane through the edge that is
    perpendicular to its face, weighted by ``boundary_weight * |e|^2``, so
    open boundaries resist being moved.

    Args:
        vertices: (V, 3) float positions, metres.
        faces: (F, 3) int vertex indices.
        boundary_weight: relative weight of boundary constraint planes.

    Returns:
        (V, 4, 4) float64 symmetric quadrics acting on homogeneous positions.
    """
    X = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    V = X.shape[0]
    n = _face_normals(X, F)
    dbl_area = np.linalg.norm(n, axis=1)
    ok = dbl_area > 0
    unit = np.zeros_like(n)
    unit[ok] = n[ok] / dbl_area[ok, None]
    planes = np.concatenate([unit, -np.einsum("ij,ij->i", unit, X[F[:, 0]])[:, None]], axis=1)
    Kf = (0.5 * dbl_area)[:, None, None] * planes[:, :, None] * planes[:, None, :]
    Q = np.zeros((V, 16), dtype=np.float64)
    Kf16 = Kf.reshape(-1, 16)
    for c in range(3):
        np.add.at(Q, F[:, c], Kf16)

    # Boundary constraint planes.
    he = _edges_of_faces(F)
    key = np.sort(he, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    bmask = cnt[inv] == 1
    if np.any(bmask):
        hb = he[bmask]
        fb = np.repeat(np.arange(F.shape[0]), 3)[bmask]
        p, q = X[hb[:, 0]], X[hb[:, 1]]
        e = q - p
        m = _cross(e, unit[fb])
        mn = np.linalg.norm(m, axis=1)
        good = mn > 0
        m[good] /= mn[good, None]
        m[~good] = 0.0
        bplanes = np.concatenate([m, -np.einsum("ij,ij->i", m, p)[:, None]], axis=1)
        wb = boundary_weight * np.einsum("ij,ij->i", e, e)
        Kb = (wb[:, None, None] * bplanes[:, :, None] * bplanes[:, None, :]).reshape(-1, 16)
        np.add.at(Q, hb[:, 0], Kb)
        np.add.at(Q, hb[:, 1], Kb)
    return Q.reshape(V, 4, 4)


def _pair_costs(Q: np.ndarray, Xh: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Costs of collapsing edges (a, b): (keep a, keep b), each (E,)."""
    Qs = Q[a] + Q[b]
    ca = np.einsum("ki,kij,kj->k", Xh[a], Qs, Xh[a])
    cb = np.einsum("ki,kij,kj->k", Xh[b], Qs, Xh[b])
    return ca, cb


# --------------------------------------------------------------------------
# Decimation
# --------------------------------------------------------------------------


def decimate_qem(vertices, faces, target_vertices) -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error edge-collapse decimation that keeps a subset of vertices.

    Quadrics are area-weighted face-plane quadrics plus boundary constraint
    planes (see :func:`vertex_quadrics`). Edges are collapsed in order of
    increasing error ``x_keep^T (Q_a + Q_b) x_keep`` (both directions of each
    edge are candidates; ties broken by the kept then the removed vertex
    index), each collapse removing one endpoint and keeping the other at its
    original position; the kept vertex inherits ``Q_a + Q_b``. A min-heap with
    lazy invalidation (per-vertex version counters) holds the candidates.
    Collapses are rejected (and the next-cheapest candidate tried) if they
    break the link condition (would make the mesh non-manifold or create
    duplicate faces), would turn a moved face's normal by 60 degrees or more
    (so no flipped or zero-area faces), would pinch the mesh by joining two
    boundary vertices through an interior edge, or would move an open
    boundary (a boundary vertex is never removed in favour of an interior
    one). Two softer guards, dropped only if nothing else is left, reject new
    slivers (quality < ``MIN_QUALITY``) and new faces that disagree with the
    input's vertex normals at all three corners. Faces that contain the
    collapsed edge (now degenerate) are removed. Deterministic: no
    randomness, and every choice is ordered by (cost, indices).

    Args:
        vertices: (V, 3) float positions, metres.
        faces: (F, 3) int vertex indices (consistently oriented triangles).
        target_vertices: number of vertices to keep, 1 <= target <= V.

    Returns:
        keep: (target,) int64 sorted indices of the kept original vertices.
        new_faces: (F', 3) int64 surviving faces (original order and
            orientation) re-indexed into ``vertices[keep]``.

    Raises:
        RuntimeError: if no valid collapse remains before the target is met.
    """
    X = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {X.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {F.shape}")
    V = X.shape[0]
    target = int(target_vertices)
    if not 1 <= target <= V:
        raise ValueError(f"target_vertices must be in [1, {V}], got {target}")
    if target == V:
        return np.arange(V, dtype=np.int64), F.copy()

    # Drop input faces that are degenerate by index.
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    collapser = _EdgeCollapser(X, F)
    collapser.run(target)
    return collapser.result()


class _EdgeCollapser:
    """The mutable state of one :func:`decimate_qem` run and its collapse steps.

    Attributes:
        X: (V, 3) float64 input positions, metres (never moved).
        Q: (V, 4, 4) float64 quadrics; a kept vertex accumulates those it absorbs.
        Xh: (V, 4) homogeneous positions.
        vn: (V, 3) area-weighted unit vertex normals of the input (orientation guard).
        uedges: (E, 2) int64 sorted unique input edges.
        bd: per vertex, whether it is (or absorbed) a boundary vertex.
        faces_l: per face, its [i, j, k] (rewritten as vertices collapse).
        face_alive, vf, alive, ver: live faces, faces per vertex, live vertices,
            per-vertex version counters (lazy heap invalidation).
        strict: whether the soft quality and orientation guards are on.
    """

    def __init__(self, X: np.ndarray, F: np.ndarray):
        V = X.shape[0]
        self.X = X
        self.V = V
        self.Q = vertex_quadrics(X, F)
        self.Xh = np.concatenate([X, np.ones((V, 1))], axis=1)
        # Area-weighted unit vertex normals of the input surface (orientation guard).
        vn = np.zeros((V, 3))
        fn0 = _face_normals(X, F)
        for c in range(3):
            np.add.at(vn, F[:, c], fn0)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        self.vn = vn

        # Boundary vertices: endpoints of edges used by exactly one face.
        key = np.sort(_edges_of_faces(F), axis=1)
        self.uedges, cnt = np.unique(key, axis=0, return_counts=True)
        boundary = np.zeros(V, dtype=bool)
        boundary[self.uedges[cnt == 1].ravel()] = True
        self.bd = boundary.tolist()

        self.faces_l = F.tolist()
        self.face_alive = [True] * len(self.faces_l)
        self.vf: list[set[int]] = [set() for _ in range(V)]
        for f, (i, j, k) in enumerate(self.faces_l):
            self.vf[i].add(f)
            self.vf[j].add(f)
            self.vf[k].add(f)
        self.alive = [True] * V
        self.ver = [0] * V
        self.strict = True  # quality guard on; switched off if we run out of collapses

    def entries(self, a_arr: np.ndarray, b_arr: np.ndarray) -> list:
        """Heap entries (cost, keep, remove, version of keep, version of remove) of the
        edges (a_arr[i], b_arr[i]) in both directions allowed on the boundary."""
        bd, ver = self.bd, self.ver
        ca, cb = _pair_costs(self.Q, self.Xh, a_arr, b_arr)
        out = []
        for a, b, c1, c2 in zip(a_arr.tolist(), b_arr.tolist(), ca.tolist(), cb.tolist()):
            # Never remove a boundary vertex in favour of an interior one.
            if not (bd[b] and not bd[a]):
                out.append((c1, a, b, ver[a], ver[b]))
            if not (bd[a] and not bd[b]):
                out.append((c2, b, a, ver[b], ver[a]))
        return out

    def all_edges(self) -> np.ndarray:
        """(E, 2) int64 sorted unique edges of the live faces."""
        idx = [f for f, ok in enumerate(self.face_alive) if ok]
        if not idx:
            return np.zeros((0, 2), dtype=np.int64)
        Fc = np.asarray([self.faces_l[f] for f in idx], dtype=np.int64)
        return np.unique(np.sort(_edges_of_faces(Fc), axis=1), axis=0)

    def ring(self, v: int) -> set:
        """The vertices sharing a live face with v."""
        s = set()
        for f in self.vf[v]:
            s.update(self.faces_l[f])
        s.discard(v)
        return s

    def _breaks_topology(self, a: int, b: int, shared: set) -> bool:
        """Whether collapsing b into a breaks manifoldness, pinches the mesh or the link
        condition (``shared``: the faces of the edge)."""
        bd, vf, faces_l = self.bd, self.vf, self.faces_l
        ns = len(shared)
        if ns == 0 or ns > 2:
            return True
        if ns == 1 and not (bd[a] and bd[b]):
            return True  # a lone face on an interior edge: non-manifold input
        if ns == 2 and bd[a] and bd[b]:
            return True  # interior edge joining two boundary vertices: would pinch
        opp = set()
        for f in shared:
            opp.update(faces_l[f])
        opp.discard(a)
        opp.discard(b)
        if (self.ring(a) & self.ring(b)) != opp:
            return True  # link condition
        if ns == 1:
            (c,) = opp
            if bd[c] and len(vf[a] & vf[c]) == 1 and len(vf[b] & vf[c]) == 1:
                return True  # isolated triangle would become degenerate
        return False

    def _spoils_faces(self, a: int, b: int, shared: set, moved: list) -> bool:
        """Whether the faces ``moved`` from b to a would turn too far, become slivers or face
        against the input surface (the last two while strict), or duplicate a face of a."""
        X = self.X
        tri = np.asarray([self.faces_l[f] for f in moved], dtype=np.int64)
        new = np.where(tri == b, a, tri)
        n_old = _face_normals(X, tri)
        n_new = _face_normals(X, new)
        dots = np.einsum("ij,ij->i", n_old, n_new)
        lim = MIN_NORMAL_COS * np.linalg.norm(n_old, axis=1) * np.linalg.norm(n_new, axis=1)
        if np.any(dots <= lim):
            return True
        if self.strict:
            q_new = _quality(X, new, n_new)
            if q_new.min() < MIN_QUALITY and q_new.min() < _quality(X, tri, n_old).min():
                return True
            # each new face must face the same way as the input surface at
            # one of its corners at least (stops slow drift into a flip)
            if np.any(np.einsum("kj,kcj->kc", n_new, self.vn[new]).max(axis=1) <= 0):
                return True
        # Duplicate-face guard (implied by the link condition on manifolds).
        existing = {frozenset(self.faces_l[f]) for f in self.vf[a] - shared}
        for row in new.tolist():
            if frozenset(row) in existing:
                return True
        return False

    def _commit(self, a: int, b: int, shared: set, moved: list) -> None:
        """Collapse b into a: drop the edge's faces, move b's others to a, merge quadrics."""
        vf, faces_l = self.vf, self.faces_l
        fa = vf[a]
        for f in shared:
            self.face_alive[f] = False
            for v in faces_l[f]:
                if v != b:
                    vf[v].discard(f)
        for f in moved:
            row = faces_l[f]
            row[row.index(b)] = a
            fa.add(f)
        vf[b] = set()
        self.alive[b] = False
        self.Q[a] += self.Q[b]
        self.ver[a] += 1
        self.bd[a] = self.bd[a] or self.bd[b]

    def try_collapse(self, a: int, b: int) -> bool:
        """Collapse b into a (keep a) if valid; return whether it happened."""
        fb = self.vf[b]
        shared = self.vf[a] & fb
        if self._breaks_topology(a, b, shared):
            return False
        moved = sorted(fb - shared)
        if moved and self._spoils_faces(a, b, shared, moved):
            return False
        self._commit(a, b, shared, moved)
        return True

    def _push_ring(self, heap: list, a: int) -> None:
        """Push the new candidates of the edges around a (after a collapse into a)."""
        nbr = np.asarray(sorted(self.ring(a)), dtype=np.int64)
        if nbr.size:
            for e in self.entries(np.full(nbr.shape, a, dtype=np.int64), nbr):
                heapq.heappush(heap, e)

    def run(self, target: int) -> None:
        """Collapse the cheapest valid candidates until ``target`` vertices are left; when the
        heap runs dry it is rebuilt from all live edges (with the soft guards off the second
        time nothing collapses)."""
        alive, ver = self.alive, self.ver
        heap = self.entries(self.uedges[:, 0], self.uedges[:, 1])
        heapq.heapify(heap)
        n_alive = self.V
        collapsed_since_rebuild = 0
        rebuilt = False
        while n_alive > target:
            if not heap:
                if rebuilt and collapsed_since_rebuild == 0:
                    if self.strict:
                        self.strict = False
                    else:
                        raise RuntimeError(
                            f"decimate_qem: no valid collapse left at {n_alive} vertices "
                            f"(target {target})")
                E = self.all_edges()
                heap = self.entries(E[:, 0], E[:, 1])
                heapq.heapify(heap)
                rebuilt = True
                collapsed_since_rebuild = 0
                continue
            _, a, b, va, vb = heapq.heappop(heap)
            if not (alive[a] and alive[b]) or ver[a] != va or ver[b] != vb:
                continue
            if not self.try_collapse(a, b):
                continue
            n_alive -= 1
            collapsed_since_rebuild += 1
            self._push_ring(heap, a)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """keep (target,) int64 sorted kept vertices; new_faces (F', 3) int64 into them."""
        keep = np.flatnonzero(np.asarray(self.alive)).astype(np.int64)
        remap = np.full(self.V, -1, dtype=np.int64)
        remap[keep] = np.arange(keep.size, dtype=np.int64)
        surv = [self.faces_l[f] for f, ok in enumerate(self.face_alive) if ok]
        return keep, remap[np.asarray(surv, dtype=np.int64).reshape(-1, 3)]


# --------------------------------------------------------------------------
# Up-sampling
# --------------------------------------------------------------------------


def _candidate_sqdist(P, tri_pts, cand):
    """Squared distances (n, k) from points P (n, 3) to candidate triangles cand (n, k)."""
    T = tri_pts[cand]  # (n, k, 3, 3)
    Pk = np.broadcast_to(P[:, None, :], T.shape[:2] + (3,))
    w = closest_point_barycentric(Pk, T[:, :, 0], T[:, :, 1], T[:, :, 2])
    r = Pk - np.einsum("nkj,nkjd->nkd", w, T)
    return np.einsum("nkd,nkd->nk", r, r)


def _update_best(best_t, best_d2, rows, cand, d2):
    """Keep, per row, the candidate with the smallest (sqdist, triangle index)."""
    # smallest distance first, ties to the lowest triangle index
    key_t = np.where(d2 == d2.min(axis=1, keepdims=True), cand, np.iinfo(np.int64).max)
    j = np.argmin(key_t, axis=1)
    r = np.arange(cand.shape[0])
    t, d = cand[r, j], d2[r, j]
    cur_t, cur_d = best_t[rows], best_d2[rows]
    better = (d < cur_d) | ((d == cur_d) & (t < cur_t))
    best_t[rows[better]] = t[better]
    best_d2[rows[better]] = d[better]


def barycentric_upsampling(fine_vertices, coarse_vertices, coarse_faces,
                           k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric up-sampling weights from a coarse mesh to fine vertices.

    Every fine vertex is projected onto its closest point on the coarse
    triangle mesh (point-triangle projection clamped into the triangle); its
    row holds the three vertex indices of that triangle and the barycentric
    weights of the projection. Ties (equal distance, e.g. a fine vertex that
    is itself a coarse vertex) go to the lowest triangle index.

    The closest triangle is exact, not approximate: triangles are grouped by
    size (centroid-to-corner radius, in doublings); in each group the nearest
    centroids are tested, and a point is re-queried with twice as many
    candidates until no untested triangle of the group can be closer
    (``|p - centroid| - radius_max_of_group > best distance``).

    Args:
        fine_vertices: (Vf, 3) float positions, metres.
        coarse_vertices: (Vc, 3) float positions, metres.
        coarse_faces: (Fc, 3) int indices into coarse_vertices.
        k: initial number of nearest centroids tested per size group.

    Returns:
        idx: (Vf, 3) int64 indices into coarse_vertices.
        w: (Vf, 3) float64 non-negative weights summing to 1, such that
            ``fine ≈ (w[..., None] * coarse[idx]).sum(-2)``.
    """
    P = np.ascontiguousarray(fine_vertices, dtype=np.float64)
    C = np.ascontiguousarray(coarse_vertices, dtype=np.float64)
    Fc = np.ascontiguousarray(coarse_faces, dtype=np.int64)
    if Fc.ndim != 2 or Fc.shape[0] == 0 or Fc.shape[1] != 3:
        raise ValueError(f"coarse_faces must be a non-empty (F, 3) array, got {Fc.shape}")
    n = P.shape[0]
    tri_pts = C[Fc]  # (Fc, 3, 3)
    cent = tri_pts.mean(axis=1)
    radius = np.linalg.norm(tri_pts - cent[:, None, :], axis=2).max(axis=1)
    r_med = float(np.median(radius))
    if r_med > 0:
        group = np.floor(np.log2(np.maximum(radius, r_med) / r_med)).astype(np.int64)
    else:
        group = np.zeros(Fc.shape[0], dtype=np.int64)

    best_t = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
    best_d2 = np.full(n, np.inf)
    chunk = 1 << 18  # (point, candidate) pairs per batch
    for g in np.unique(group).tolist():
        ids = np.flatnonzero(group == g)
        r_g = float(radius[ids].max())
        tree = cKDTree(cent[ids])
        kk = int(min(k, ids.size))
        todo = np.arange(n)
        while todo.size:
            step = max(1, chunk // kk)
            dk_all = np.empty(todo.size)
            for s in range(0, todo.size, step):
                rows = todo[s:s + step]
                dk, cand = tree.query(P[rows], k=kk)
                dk = dk.reshape(rows.size, kk)
                cand = ids[cand.reshape(rows.size, kk)]
                _update_best(best_t, best_d2, rows, cand,
                             _candidate_sqdist(P[rows], tri_pts, cand))
                dk_all[s:s + step] = dk[:, -1]
            if kk == ids.size:
                break
            todo = todo[np.sqrt(best_d2[todo]) >= dk_all - r_g]
            kk = int(min(2 * kk, ids.size))

    T = tri_pts[best_t]
    w = closest_point_barycentric(P, T[:, 0], T[:, 1], T[:, 2])
    return Fc[best_t].astype(np.int64), w.astype(np.float64)


# --------------------------------------------------------------------------
# Laplacians
# --------------------------------------------------------------------------


def adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """0/1 symmetric vertex adjacency (V, V) CSR float64 from face edges."""
    F = np.asarray(faces, dtype=np.int64)
    e = _edges_of_faces(F)
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    A = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, n_vertices))
    A.sum_duplicates()
    A.sort_indices()
    A.data[:] = 1.0
    return A


def normalized_laplacian(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """L = I - D^{-1/2} A D^{-1/2} (V, V) CSR float64; isolated vertices get L_vv = 1."""
    A = adjacency(faces, n_vertices)
    deg = np.asarray(A.sum(axis=1)).ravel()
    with np.errstate(divide="ignore"):
        dinv = np.where(deg > 0, 1.0 / np.sqrt(deg), 0.0)
    S = sp.diags(dinv) @ A @ sp.diags(dinv)
    L = (sp.identity(n_vertices, format="csr") - S).tocsr()
    L.sort_indices()
    return L


# --------------------------------------------------------------------------
# Hierarchy
# --------------------------------------------------------------------------


@dataclass
class MeshHierarchy:
    """A CoMA-style multi-resolution mesh hierarchy.

    Attributes:
        vertices: per level, (V_l, 3) float64 rest positions, metres; level 0
            is the input mesh, ``vertices[l + 1] == vertices[l][down[l]]``.
        faces: per level, (F_l, 3) int64 triangle indices into that level.
        down: len L-1; ``down[l]`` (V_{l+1},) int64 indices into level l.
        up_index: len L-1; (V_l, 3) int64 indices into level l+1.
        up_weight: len L-1; (V_l, 3) float64 barycentric weights (rows sum to 1).
    """

    vertices: list
    faces: list
    down: list
    up_index: list
    up_weight: list

    def n_levels(self) -> int:
        """Number of levels L (input included)."""
        return len(self.vertices)

    def sizes(self) -> list[int]:
        """Vertex count of each level, [V_0, ..., V_{L-1}]."""
        return [int(v.shape[0]) for v in self.vertices]

    def adjacency(self, level: int) -> sp.csr_matrix:
        """0/1 adjacency (V_level, V_level) CSR float64 from the level's face edges."""
        return adjacency(self.faces[level], self.vertices[level].shape[0])

    def laplacian(self, level: int) -> sp.csr_matrix:
        """Symmetric normalised Laplacian L = I - D^{-1/2} A D^{-1/2}.

        Returns:
            (V_level, V_level) scipy.sparse CSR float64, eigenvalues in [0, 2].
        """
        return normalized_laplacian(self.faces[level], self.vertices[level].shape[0])

    def neighbours(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Rescaled Laplacian L~ = L - I = -D^{-1/2} A D^{-1/2} in padded gather form.

        Returns:
            idx: (V, K) int64 neighbour indices, K = max degree of the level;
                padded slots point at the vertex itself.
            w: (V, K) float32 weights, 0 in padded slots, such that
                ``(L~ x)[v] = sum_k w[v, k] * x[idx[v, k]]``.
        """
        A = self.adjacency(level)
        V = A.shape[0]
        deg = np.diff(A.indptr)
        K = int(max(deg.max(initial=0), 1))
        with np.errstate(divide="ignore"):
            dinv = np.where(deg > 0, 1.0 / np.sqrt(deg), 0.0)
        idx = np.repeat(np.arange(V, dtype=np.int64)[:, None], K, axis=1)
        w = np.zeros((V, K), dtype=np.float64)
        rows = np.repeat(np.arange(V), deg)
        slot = np.arange(A.indices.size) - A.indptr[rows]
        cols = A.indices.astype(np.int64)
        idx[rows, slot] = cols
        w[rows, slot] = -dinv[rows] * dinv[cols]
        return idx, w.astype(np.float32)

    def downsample(self, x: np.ndarray, level: int) -> np.ndarray:
        """Select the kept vertices: (..., V_level, C) -> (..., V_{level+1}, C)."""
        x = np.asarray(x)
        return np.take(x, self.down[level], axis=-2)

    def upsample(self, x: np.ndarray, level: int) -> np.ndarray:
        """Barycentric interpolation: (..., V_{level+1}, C) -> (..., V_level, C)."""
        x = np.asarray(x)
        idx, w = self.up_index[level], self.up_weight[level]
        g = np.take(x, idx.reshape(-1), axis=-2)
        g = g.reshape(x.shape[:-2] + idx.shape + x.shape[-1:])  # (..., V, 3, C)
        return np.einsum("vk,...vkc->...vc", w.astype(np.result_type(x.dtype, np.float32)), g)

    # ---- persistence ------------------------------------------------------

    def to_arrays(self) -> dict:
        """Flat dict of named arrays (what ``save`` writes)."""
        out = {"n_levels": np.asarray(self.n_levels(), dtype=np.int64)}
        for i in range(self.n_levels()):
            out[f"vertices_{i}"] = np.asarray(self.vertices[i], dtype=np.float64)
            out[f"faces_{i}"] = np.asarray(self.faces[i], dtype=np.int64)
        for i in range(self.n_levels() - 1):
            out[f"down_{i}"] = np.asarray(self.down[i], dtype=np.int64)
            out[f"up_index_{i}"] = np.asarray(self.up_index[i], dtype=np.int64)
            out[f"up_weight_{i}"] = np.asarray(self.up_weight[i], dtype=np.float64)
        return out

    def save(self, path) -> None:
        """Write a single uncompressed .npz (no pickled objects)."""
        path = os.fspath(path)
        with open(path, "wb") as fh:
            np.savez(fh, **self.to_arrays())

    @classmethod
    def load(cls, path) -> "MeshHierarchy":
        """Read a hierarchy written by ``save`` (allow_pickle=False)."""
        with np.load(os.fspath(path), allow_pickle=False) as z:
            return cls.from_arrays(z)

    @classmethod
    def from_arrays(cls, z) -> "MeshHierarchy":
        """The hierarchy of :meth:`to_arrays`' named arrays (a dict or an open npz)."""
        n = int(np.asarray(z["n_levels"]).reshape(-1)[0])
        return cls(
            vertices=[np.asarray(z[f"vertices_{i}"]) for i in range(n)],
            faces=[np.asarray(z[f"faces_{i}"]) for i in range(n)],
            down=[np.asarray(z[f"down_{i}"]) for i in range(n - 1)],
            up_index=[np.asarray(z[f"up_index_{i}"]) for i in range(n - 1)],
            up_weight=[np.asarray(z[f"up_weight_{i}"]) for i in range(n - 1)],
        )


def build_hierarchy(vertices, faces, n_down: int = 4, factor: int = 2) -> MeshHierarchy:
    """Build an (n_down + 1)-level hierarchy; each level keeps ceil(V / factor) vertices.

    Args:
        vertices: (V, 3) float rest positions, metres.
        faces: (F, 3) int triangle indices.
        n_down: number of down-sampling steps.
        factor: vertex-count reduction per step.

    Returns:
        MeshHierarchy with n_down + 1 levels (level 0 = the input).
    """
    X = np.array(vertices, dtype=np.float64)
    F = np.array(faces, dtype=np.int64)
    verts, facs, downs, upi, upw = [X], [F], [], [], []
    for _ in range(int(n_down)):
        target = int(math.ceil(verts[-1].shape[0] / factor))
        keep, nf = decimate_qem(verts[-1], facs[-1], target)
        cv = verts[-1][keep]
        idx, w = barycentric_upsampling(verts[-1], cv, nf)
        verts.append(cv)
        facs.append(nf)
        downs.append(keep)
        upi.append(idx)
        upw.append(w)
    return MeshHierarchy(verts, facs, downs, upi, upw)


def hierarchy_cache_key(vertices, faces, n_down: int = 4) -> str:
    """sha256 hex of (faces as '<i4', vertices rounded to 1e-6 as '<f8', n_down)."""
    return _mesh_key(vertices, faces, n_down, decimals=6)


def _mesh_key(vertices, faces, number: int, decimals: int | None = None) -> str:
    """sha256 hex of (faces as '<i4', vertices (rounded to ``decimals`` if given) as '<f8',
    the number), -0.0 counted as 0.0."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(faces).astype("<i4").tobytes())
    v = np.asarray(vertices, dtype=np.float64)
    v = (np.round(v, decimals) if decimals is not None else v) + 0.0  # +0.0: no -0.0
    h.update(np.ascontiguousarray(v).astype("<f8").tobytes())
    h.update(str(int(number)).encode())
    return h.hexdigest()


def cached_decimation(vertices, faces, target_vertices, cache_dir) -> tuple[np.ndarray, np.ndarray]:
    """:func:`decimate_qem`, stored once per input under ``cache_dir``.

    The file is ``cache_dir/decimation_<sha256>.npz``, keyed by the exact input (faces as
    '<i4', vertices as '<f8', the target); it is written atomically, so worker processes that
    decimate the same body at once each write a complete file.

    Returns:
        keep: (target,) int64 kept vertex indices; new_faces: (F', 3) int64 (as decimate_qem).
    """
    cache_dir = os.fspath(cache_dir)
    path = os.path.join(cache_dir, f"decimation_{_mesh_key(vertices, faces, target_vertices)}.npz")
    if os.path.exists(path):
        with np.load(path) as d:
            return d["keep"].astype(np.int64), d["faces"].astype(np.int64)
    keep, new_faces = decimate_qem(vertices, faces, target_vertices)
    os.makedirs(cache_dir, exist_ok=True)
    from cape_addon.core.atomic import replaced

    with replaced(path, "decimation cache") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, keep=keep, faces=new_faces)
    return keep, new_faces


def cached_hierarchy(vertices, faces, cache_dir, n_down: int = 4) -> MeshHierarchy:
    """Load the hierarchy of this mesh from ``cache_dir``, building it once if absent.

    The file is ``cache_dir/mesh_hierarchy_<sha256>.npz`` with the key of
    :func:`hierarchy_cache_key`; it is written atomically.
    """
    cache_dir = os.fspath(cache_dir)
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"mesh_hierarchy_{hierarchy_cache_key(vertices, faces, n_down)}.npz")
    if os.path.exists(path):
        return MeshHierarchy.load(path)
    hier = build_hierarchy(vertices, faces, n_down=n_down)
    from cape_addon.core.atomic import replaced

    with replaced(path, "hierarchy cache") as tmp:
        hier.save(tmp)
    return hier


# --------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------


def _load_anny_body():
    import anny  # optional dependency, only for the benchmark

    m = anny.Anny()
    out = m()
    return out["rest_vertices"][0].double().numpy(), m.faces.numpy()


def _bench() -> None:
    t0 = time.perf_counter()
    V, F = _load_anny_body()
    t1 = time.perf_counter()
    print(f"anny body: {V.shape[0]} vertices, {F.shape[0]} faces (loaded in {t1 - t0:.1f} s)")
    t0 = time.perf_counter()
    h = build_hierarchy(V, F, n_down=4)
    t1 = time.perf_counter()
    print(f"build_hierarchy(anny, n_down=4): sizes {h.sizes()} in {t1 - t0:.2f} s")
    t0 = time.perf_counter()
    keep, nf = decimate_qem(V, F, 6890)
    t1 = time.perf_counter()
    h2 = build_hierarchy(V[keep], nf, n_down=4)
    t2 = time.perf_counter()
    print(f"decimate_qem(anny -> 6890) in {t1 - t0:.2f} s; "
          f"build_hierarchy: sizes {h2.sizes()} in {t2 - t1:.2f} s")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", action="store_true", help="time the build on the Anny body")
    args = ap.parse_args(argv)
    if args.bench:
        _bench()
    else:
        ap.print_help()


if __name__ == "__main__":
    main()
