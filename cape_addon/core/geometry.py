"""Mesh geometry in numpy only (no scipy: Blender ships numpy, not scipy): normals, closest
points on triangles and on a mesh."""
from __future__ import annotations

import numpy as np


class VertexNormals:
    """Area-weighted unit vertex normals of one triangle list, for many vertex sets: the
    corner → vertex grouping is worked out once, each call is a gather and a segmented sum.

    Args:
        F: (F, 3) triangles.
        n_vertices: V (vertices in no triangle get a zero normal).
    """

    def __init__(self, F: np.ndarray, n_vertices: int):
        self.F = np.asarray(F, dtype=np.int64)
        corners = self.F.reshape(-1)
        self.order = np.argsort(corners, kind="stable") // 3  # face of each corner, grouped by vertex
        counts = np.bincount(corners, minlength=n_vertices)
        self.used = np.flatnonzero(counts)
        first = np.cumsum(counts) - counts  # each vertex's first corner in `order`
        self.starts = first[self.used]
        self.n_vertices = n_vertices
        # for soa(): each vertex's faces as a padded (valence, V) table (index len(F) = a zero
        # face), so the sum is `valence` contiguous gathers instead of a segmented reduction
        # (2× faster on the open body, valence ≤ 8); meshes with a high-valence vertex keep the
        # segmented sum rather than a mostly empty table
        k = int(counts.max(initial=0))
        self.table = None
        if 0 < k <= 16:
            slot = np.arange(len(corners)) - np.repeat(first, counts)  # corner's place among its vertex's
            table = np.full((k, n_vertices), len(self.F), np.int64)
            table[slot, np.repeat(np.arange(n_vertices), counts)] = self.order
            self.table = table

    def soa(self, P: np.ndarray) -> np.ndarray:
        """(3, B, V) vertices, component-major → (3, B, V) unit normals, same dtype (the fast
        layout: every step works on contiguous (B, ·) arrays)."""
        F = self.F
        a = P[:, :, F[:, 0]]
        e1, e2 = P[:, :, F[:, 1]] - a, P[:, :, F[:, 2]] - a
        fn = np.stack([e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]])
        if self.table is not None:
            fn = np.concatenate([fn, np.zeros(fn.shape[:2] + (1,), fn.dtype)], axis=2)
            n = fn[:, :, self.table[0]]
            for row in self.table[1:]:
                n += fn[:, :, row]
        else:
            n = np.zeros(P.shape[:2] + (self.n_vertices,), P.dtype)
            n[:, :, self.used] = np.add.reduceat(fn[:, :, self.order], self.starts, axis=2)
        return n / np.maximum(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), 1e-12)

    def __call__(self, V: np.ndarray) -> np.ndarray:
        """(B?, V, 3) vertices → (B?, V, 3) float64 unit normals."""
        V = np.asarray(V, dtype=np.float64)
        F = self.F
        fn = np.cross(V[..., F[:, 1], :] - V[..., F[:, 0], :], V[..., F[:, 2], :] - V[..., F[:, 0], :])
        n = np.zeros(V.shape[:-2] + (self.n_vertices, 3))
        n[..., self.used, :] = np.add.reduceat(fn[..., self.order, :], self.starts, axis=-2)
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of a triangle list (F, 3), each as (low, high),
    sorted."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (B?, V, 3) of (B?, V, 3) vertices and (F, 3) triangles."""
    return VertexNormals(F, np.shape(V)[-2])(V)


def closest_point_barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                              c: np.ndarray) -> np.ndarray:
    """Barycentric weights of the closest point of triangle (a, b, c) to p.

    Region-based projection (vertex, edge and face regions of the triangle),
    so points in a vertex region get exactly one weight 1.

    Args:
        p, a, b, c: (..., 3) float64 points, metres.

    Returns:
        (..., 3) float64 non-negative weights summing to 1.
    """
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c
    d1 = np.einsum("...i,...i->...", ab, ap)
    d2 = np.einsum("...i,...i->...", ac, ap)
    d3 = np.einsum("...i,...i->...", ab, bp)
    d4 = np.einsum("...i,...i->...", ac, bp)
    d5 = np.einsum("...i,...i->...", ab, cp)
    d6 = np.einsum("...i,...i->...", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    shape = d1.shape
    w = np.empty(shape + (3,), dtype=np.float64)
    done = np.zeros(shape, dtype=bool)

    def assign(mask, u, v, t):
        m = mask & ~done
        w[m, 0] = u[m] if isinstance(u, np.ndarray) else u
        w[m, 1] = v[m] if isinstance(v, np.ndarray) else v
        w[m, 2] = t[m] if isinstance(t, np.ndarray) else t
        done[m] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), 1.0, 0.0, 0.0)
        assign((d3 >= 0) & (d4 <= d3), 0.0, 1.0, 0.0)
        s = d1 / (d1 - d3)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1.0 - s, s, 0.0)
        assign((d6 >= 0) & (d5 <= d6), 0.0, 0.0, 1.0)
        s = d2 / (d2 - d6)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1.0 - s, 0.0, s)
        s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        assign((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), 0.0, 1.0 - s, s)
        den = 1.0 / (va + vb + vc)
        sv, sw = vb * den, vc * den
        assign(np.ones(shape, dtype=bool), 1.0 - sv - sw, sv, sw)
    w = np.nan_to_num(w, nan=1.0 / 3.0, posinf=1.0 / 3.0, neginf=1.0 / 3.0)
    np.clip(w, 0.0, None, out=w)
    w /= w.sum(axis=-1, keepdims=True)
    return w


def knn(query: np.ndarray, points: np.ndarray, k: int, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest ``points`` (N, 3) of each ``query`` (Q, 3), brute force in chunks.

    Returns:
        (idx (Q, k) int64, squared distances (Q, k)), nearest first.
    """
    query = np.asarray(query, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points))
    idx = np.empty((len(query), k), np.int64)
    d2 = np.empty((len(query), k))
    pn = (points * points).sum(1)
    for s in range(0, len(query), chunk):
        q = query[s:s + chunk]
        D = (q * q).sum(1)[:, None] - 2.0 * q @ points.T + pn[None]
        part = np.argpartition(D, k - 1, axis=1)[:, :k]
        dp = np.take_along_axis(D, part, 1)
        order = np.argsort(dp, axis=1, kind="stable")
        idx[s:s + chunk] = np.take_along_axis(part, order, 1)
        d2[s:s + chunk] = np.maximum(np.take_along_axis(dp, order, 1), 0.0)
    return idx, d2


def vertex_faces(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V, M) triangles around each vertex, padded with -1."""
    F = np.asarray(F)
    tri = np.repeat(np.arange(len(F)), 3)
    v = F.ravel()
    order = np.argsort(v, kind="stable")
    v, tri = v[order], tri[order]
    counts = np.bincount(v, minlength=n_vertices)
    M = int(counts.max()) if len(counts) else 0
    out = np.full((n_vertices, M), -1, np.int64)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(v)) - start[v]
    out[v, slot] = tri
    return out


def closest_points_on_mesh(P: np.ndarray, V: np.ndarray, F: np.ndarray, k_vertices: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of each point of ``P`` on the triangle mesh (V, F), among the triangles
    around its ``k_vertices`` nearest mesh vertices (exact unless the mesh is very uneven).

    Returns:
        tri (Q,) int64 triangle index, bary (Q, 3) barycentric weights, dist (Q,) distance.
    """
    P = np.asarray(P, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    nn, _ = knn(P, V, k_vertices)
    vf = vertex_faces(F, len(V))
    cand = vf[nn].reshape(len(P), -1)  # (Q, k*M), -1 padded
    cand_safe = np.where(cand < 0, 0, cand)
    T = V[F[cand_safe]]  # (Q, C, 3, 3)
    Pk = np.broadcast_to(P[:, None, :], T.shape[:2] + (3,))
    w = closest_point_barycentric(Pk, T[:, :, 0], T[:, :, 1], T[:, :, 2])
    q = np.einsum("qcj,qcjd->qcd", w, T)
    d2 = ((Pk - q) ** 2).sum(-1)
    d2[cand < 0] = np.inf
    j = np.argmin(d2, axis=1)
    r = np.arange(len(P))
    return cand[r, j], w[r, j], np.sqrt(d2[r, j])


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(V,) area around each vertex, m²: a third of each triangle's area to each of its corners
    ((V, 3) vertices, metres; (F, 3) triangles)."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    t = V[F]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    out = np.zeros(len(V))
    np.add.at(out, F.ravel(), np.repeat(area / 3.0, 3))
    return out


def components(edges: np.ndarray, select: np.ndarray) -> np.ndarray:
    """(V,) int64 connected-component labels of the selected vertices (``select`` (V,) bool) over
    the edges (E, 2) whose two ends are both selected; each component is labelled by its smallest
    vertex index, unselected vertices by -1. (Numpy only: hooking and pointer jumping.)"""
    select = np.asarray(select, bool)
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    e = e[select[e[:, 0]] & select[e[:, 1]]]
    u, v = e[:, 0], e[:, 1]
    lab = np.arange(len(select), dtype=np.int64)
    while True:
        m = np.minimum(lab[u], lab[v])
        new = lab.copy()
        np.minimum.at(new, lab[u], m)  # hook each root onto the smaller root across an edge
        np.minimum.at(new, lab[v], m)
        while True:  # pointer jumping: every vertex straight to its root
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, lab):
            break
        lab = new
    return np.where(select, lab, -1)


def enclosed_patches(edges: np.ndarray, select: np.ndarray, areas: np.ndarray, max_area: float) -> np.ndarray:
    """(V,) bool: the vertices of the connected patches of ``select`` (V,) bool over the mesh's
    ``edges`` (E, 2) (:func:`mesh_edges`) whose area (``areas`` (V,) m², :func:`vertex_areas`) is
    below ``max_area`` m² and which some unselected vertex borders (a patch that is a whole mesh
    island of its own is left out)."""
    select = np.asarray(select, bool)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    lab = components(edges, select)
    roots = np.flatnonzero(select & (lab == np.arange(len(select))))
    size = np.zeros(len(select))
    np.add.at(size, lab[select], np.asarray(areas, np.float64)[select])
    bordered = np.zeros(len(select), bool)
    cross = select[edges[:, 0]] != select[edges[:, 1]]
    inner = np.where(select[edges[cross, 0]], edges[cross, 0], edges[cross, 1])
    bordered[lab[inner]] = True
    small = np.zeros(len(select), bool)
    small[roots] = (size[roots] < max_area) & bordered[roots]
    return select & small[np.maximum(lab, 0)]
