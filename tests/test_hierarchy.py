"""Tests of the CoMA-style mesh hierarchy (capenet.mesh.hierarchy).

The body mesh comes from the ``body_mesh`` fixture only; every hierarchy is
built once per module. Measured on the Anny body (13,718 vertices) and its
6,890-vertex QEM decimation, one down+up round trip of the smooth field
f = sin(3x) + cos(2y) + z (metres) has a relative RMS error (RMS / std(f))
of 0.05 % - 0.6 % per level on the body and 0.14 % - 1.1 % on the 6,890 mesh,
against ~85 % for a shuffled copy of the same values; the thresholds below
leave about a factor 2 - 3 of margin.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from capenet.mesh import (MeshHierarchy, barycentric_upsampling, build_hierarchy,
                          cached_decimation, cached_hierarchy, decimate_qem, hierarchy_cache_key)
from cape_addon.core.geometry import closest_point_barycentric

REPO = Path(__file__).resolve().parents[1]

SMOOTH_REL_RMS_MAX = 0.03      # per level; measured max 0.0112 (6,890 mesh, 862 -> 431)
SHUFFLED_REL_RMS_MIN = 0.5     # measured ~0.85
SMOOTH_VS_SHUFFLED_RATIO = 20  # measured >= 80


# --------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------


# body_mesh, body_hier, dec_mesh and dec_hier are session fixtures in conftest.py


@pytest.fixture(params=["body", "dec6890"])
def hier(request):
    return request.getfixturevalue({"body": "body_hier", "dec6890": "dec_hier"}[request.param])


def _grid_mesh(n=31):
    """Open, wavy n x n height-field grid on the unit square (boundary test)."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = 0.1 * np.sin(4 * x) * np.cos(3 * y)
    V = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)
    return V, F


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


def _edge_counts(F):
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _n_components(F, n):
    u, _ = _edge_counts(F)
    A = sp.coo_matrix((np.ones(len(u)), (u[:, 0], u[:, 1])), shape=(n, n))
    return csgraph.connected_components(A, directed=False)[0]


def _euler(V, F):
    u, _ = _edge_counts(F)
    return V.shape[0] - u.shape[0] + F.shape[0]


def _signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0


def _smooth(X):
    return np.sin(3 * X[:, 0]) + np.cos(2 * X[:, 1]) + X[:, 2]


def _rel_rms(h, f, level):
    rt = h.upsample(h.downsample(f[:, None], level), level)[:, 0]
    return float(np.sqrt(np.mean((rt - f) ** 2)) / np.std(f))


# --------------------------------------------------------------------------
# 1. Sizes
# --------------------------------------------------------------------------


def test_body_mesh_is_what_we_expect(body_mesh):
    V, F = body_mesh
    assert V.shape == (13718, 3) and F.shape == (27420, 3)
    _, cnt = _edge_counts(F)
    assert np.all(cnt == 2)  # closed, edge-manifold: no holes


def test_sizes_halve_body(body_hier):
    s = body_hier.sizes()
    assert body_hier.n_levels() == 5
    assert s == [13718, 6859, 3430, 1715, 858]
    assert all(s[i + 1] == math.ceil(s[i] / 2) for i in range(4))


def test_sizes_halve_dec6890(dec_mesh, dec_hier):
    assert dec_mesh[0].shape == (6890, 3)
    expected = [6890, 3445, 1723, 862, 431]
    assert all(abs(a - b) <= 1 for a, b in zip(dec_hier.sizes(), expected))
    assert dec_hier.sizes() == expected


def test_decimate_qem_outputs(body_mesh, dec_mesh):
    V, F = body_mesh
    keep, nf = decimate_qem(V, F, 6890)
    assert keep.dtype == np.int64 and nf.dtype == np.int64
    assert keep.shape == (6890,) and np.all(np.diff(keep) > 0)
    assert nf.ndim == 2 and nf.shape[1] == 3 and nf.min() >= 0 and nf.max() < 6890
    np.testing.assert_array_equal(V[keep], dec_mesh[0])
    np.testing.assert_array_equal(nf, dec_mesh[1])


# --------------------------------------------------------------------------
# 2. Kept vertices are a subset
# --------------------------------------------------------------------------


def test_kept_vertices_are_subset(hier):
    for i in range(hier.n_levels() - 1):
        d = hier.down[i]
        assert d.dtype == np.int64 and d.shape == (hier.sizes()[i + 1],)
        assert np.all(np.diff(d) > 0) and d[0] >= 0 and d[-1] < hier.sizes()[i]
        assert np.array_equal(hier.vertices[i + 1], hier.vertices[i][d])
        x = np.arange(hier.sizes()[i] * 2, dtype=np.float64).reshape(1, -1, 2)
        np.testing.assert_array_equal(hier.downsample(x, i)[0], x[0, d])


# --------------------------------------------------------------------------
# 3. Up-sampling rows
# --------------------------------------------------------------------------


def test_upsampling_rows(hier):
    for i in range(hier.n_levels() - 1):
        idx, w = hier.up_index[i], hier.up_weight[i]
        n_f, n_c = hier.sizes()[i], hier.sizes()[i + 1]
        assert idx.shape == (n_f, 3) and w.shape == (n_f, 3)
        assert idx.dtype == np.int64 and w.dtype == np.float64
        assert idx.min() >= 0 and idx.max() < n_c
        assert np.all(w >= 0)
        assert np.max(np.abs(w.sum(axis=1) - 1.0)) < 1e-9
        # each row is a triangle of the coarse mesh
        faces = {tuple(sorted(f)) for f in hier.faces[i + 1].tolist()}
        assert all(tuple(sorted(r)) in faces for r in idx.tolist())
        # kept vertices interpolate exactly from themselves
        kept = hier.down[i]
        self_w = np.where(idx[kept] == np.arange(n_c)[:, None], w[kept], 0.0).sum(axis=1)
        assert np.all(self_w >= 1.0 - 1e-12)


def test_upsampling_is_true_closest_triangle(dec_hier):
    """Brute force over every coarse triangle for a sample of fine vertices."""
    rng = np.random.default_rng(0)
    for i in (0, 3):
        P = dec_hier.vertices[i]
        C, Fc = dec_hier.vertices[i + 1], dec_hier.faces[i + 1]
        sel = rng.choice(P.shape[0], size=min(300, P.shape[0]), replace=False)
        T = C[Fc]
        d_best = np.empty(sel.size)
        for j, v in enumerate(sel):
            p = np.broadcast_to(P[v], (Fc.shape[0], 3))
            w = closest_point_barycentric(p, T[:, 0], T[:, 1], T[:, 2])
            q = np.einsum("fj,fjd->fd", w, T)
            d_best[j] = np.min(np.linalg.norm(p - q, axis=1))
        q_up = dec_hier.upsample(C, i)[sel]
        d_up = np.linalg.norm(P[sel] - q_up, axis=1)
        np.testing.assert_allclose(d_up, d_best, rtol=0, atol=1e-12)


def test_closest_point_barycentric_against_dense_sampling():
    rng = np.random.default_rng(1)
    n = 200
    a, b, c = rng.normal(size=(3, n, 3))
    p = rng.normal(size=(n, 3)) * 2
    w = closest_point_barycentric(p, a, b, c)
    assert np.all(w >= 0) and np.allclose(w.sum(1), 1.0, atol=1e-12)
    d = np.linalg.norm(p - (w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c), axis=1)
    s = np.linspace(0, 1, 161)
    u, v = np.meshgrid(s, s, indexing="ij")
    m = (u + v) <= 1
    u, v = u[m], v[m]
    samples = a[:, None] + u[None, :, None] * (b - a)[:, None] + v[None, :, None] * (c - a)[:, None]
    d_grid = np.linalg.norm(samples - p[:, None], axis=2).min(axis=1)
    assert np.all(d <= d_grid + 1e-12)
    assert np.all(d_grid - d < 0.05)  # grid spacing ~1/160 of an O(1) triangle
    # vertex regions are exact
    wa = closest_point_barycentric(a, a, b, c)
    np.testing.assert_array_equal(wa, np.tile([1.0, 0.0, 0.0], (n, 1)))


def test_barycentric_upsampling_identity():
    """Up-sampling a mesh onto itself: weight 1 on each vertex itself."""
    V, F = _grid_mesh(9)
    idx, w = barycentric_upsampling(V, V, F)
    self_w = np.where(idx == np.arange(V.shape[0])[:, None], w, 0.0).sum(axis=1)
    np.testing.assert_allclose(self_w, 1.0, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------
# 4. D.U round trip
# --------------------------------------------------------------------------


def test_round_trip_smooth_vs_shuffled(hier):
    rng = np.random.default_rng(0)
    for i in range(hier.n_levels() - 1):
        f = _smooth(hier.vertices[i])
        e_smooth = _rel_rms(hier, f, i)
        e_shuf = _rel_rms(hier, rng.permutation(f), i)
        assert e_smooth < SMOOTH_REL_RMS_MAX, (i, e_smooth)
        assert e_shuf > SHUFFLED_REL_RMS_MIN, (i, e_shuf)
        assert e_shuf > SMOOTH_VS_SHUFFLED_RATIO * e_smooth, (i, e_smooth, e_shuf)


def test_round_trip_full_chain(dec_hier):
    f = _smooth(dec_hier.vertices[0])[None, :, None].repeat(2, axis=0)  # (B=2, V, C=1)
    x = f
    for i in range(dec_hier.n_levels() - 1):
        x = dec_hier.downsample(x, i)
    assert x.shape == (2, 431, 1)
    for i in reversed(range(dec_hier.n_levels() - 1)):
        x = dec_hier.upsample(x, i)
    assert x.shape == f.shape
    err = np.sqrt(np.mean((x - f) ** 2)) / np.std(f)
    assert err < 0.04, err  # measured 0.0125


def test_round_trip_linear_field(hier):
    """A field linear in position comes back as its value at the projection."""
    c = np.array([0.3, -1.2, 0.7])
    for i in range(hier.n_levels() - 1):
        X = hier.vertices[i]
        f = X @ c + 0.25
        rt = hier.upsample(hier.downsample(f[:, None], i), i)[:, 0]
        proj = hier.upsample(hier.downsample(X, i), i)
        dist = np.linalg.norm(proj - X, axis=1)
        err = np.abs(rt - f)
        assert np.all(err <= np.linalg.norm(c) * dist + 1e-12)
        kept = hier.down[i]
        assert np.max(err[kept]) < 1e-12  # exact on kept vertices
        close = dist < 1e-4  # within 0.1 mm of the coarse surface
        assert close.sum() > kept.size  # not only the kept vertices
        assert np.max(err[close]) < 2e-4
        # the coarse surface stays close: mean distance well under an edge length
        u, _ = _edge_counts(hier.faces[i + 1])
        edge = np.linalg.norm(hier.vertices[i + 1][u[:, 0]] - hier.vertices[i + 1][u[:, 1]], axis=1)
        assert dist.mean() < 0.1 * edge.mean()


# --------------------------------------------------------------------------
# 5. Coarse meshes stay sane
# --------------------------------------------------------------------------


def test_coarse_meshes_sane(hier):
    V0, F0 = hier.vertices[0], hier.faces[0]
    chi0, comps0, vol0 = _euler(V0, F0), _n_components(F0, V0.shape[0]), _signed_volume(V0, F0)
    _, cnt0 = _edge_counts(F0)
    assert np.all(cnt0 == 2) and vol0 > 0
    for i in range(1, hier.n_levels()):
        V, F = hier.vertices[i], hier.faces[i]
        assert F.dtype == np.int64 and F.min() >= 0 and F.max() < V.shape[0]
        # no degenerate faces (by index or by area)
        assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2]))
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        assert area.min() > 0
        # no duplicate faces
        assert np.unique(np.sort(F, axis=1), axis=0).shape[0] == F.shape[0]
        # every kept vertex is used
        assert np.unique(F).size == V.shape[0]
        # closed edge-manifold, consistently oriented: each undirected edge in
        # exactly two faces, each directed half-edge exactly once
        _, cnt = _edge_counts(F)
        assert np.all(cnt == 2), f"level {i}: {np.sum(cnt == 1)} boundary edges"
        he = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        assert np.unique(he, axis=0).shape[0] == he.shape[0]
        # topology preserved
        assert _euler(V, F) == chi0
        assert _n_components(F, V.shape[0]) == comps0
        # orientation preserved (outward), volume roughly preserved
        vol = _signed_volume(V, F)
        assert vol > 0 and abs(vol - vol0) < 0.1 * vol0


def test_no_flipped_faces(hier):
    """Every coarse face agrees with the input surface's normal at one of its corners at least.

    (Corner normals can legitimately disagree with a coarse face spanning a
    sharp fold such as the lips, so one agreeing corner is what is required.)
    """
    V0, F0 = hier.vertices[0], hier.faces[0]
    fn = np.cross(V0[F0[:, 1]] - V0[F0[:, 0]], V0[F0[:, 2]] - V0[F0[:, 0]])
    vn = np.zeros_like(V0)
    for c in range(3):
        np.add.at(vn, F0[:, c], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    orig = np.arange(V0.shape[0])
    for i in range(1, hier.n_levels()):
        orig = orig[hier.down[i - 1]]
        V, F = hier.vertices[i], hier.faces[i]
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        cos = np.einsum("fj,fkj->fk", n, vn[orig[F]]).max(axis=1)
        assert cos.min() > 0, (i, int(np.sum(cos <= 0)), cos.min())
        assert np.mean(cos > 0.5) > 0.95  # measured >= 0.977 (coarsest level)


def test_open_boundary_preserved():
    V, F = _grid_mesh(31)
    h = build_hierarchy(V, F, n_down=4)
    assert h.sizes() == [961, 481, 241, 121, 61]

    def on_square_border(X):
        return (np.isclose(X[:, 0], 0) | np.isclose(X[:, 0], 1)
                | np.isclose(X[:, 1], 0) | np.isclose(X[:, 1], 1))

    for i in range(h.n_levels()):
        X, Fl = h.vertices[i], h.faces[i]
        u, cnt = _edge_counts(Fl)
        assert cnt.max() <= 2
        assert _euler(X, Fl) == 1  # still a disc
        bverts = np.unique(u[cnt == 1])
        assert (cnt == 1).sum() >= 4
        # boundary vertices are exactly the kept vertices on the square's border
        np.testing.assert_array_equal(bverts, np.flatnonzero(on_square_border(X)))
        for corner in [(0, 0), (0, 1), (1, 0), (1, 1)]:
            assert np.any(np.all(np.isclose(X[:, :2], corner), axis=1))
        # still a single consistently oriented sheet facing +z
        n = np.cross(X[Fl[:, 1]] - X[Fl[:, 0]], X[Fl[:, 2]] - X[Fl[:, 0]])
        assert np.all(n[:, 2] > 0)


# --------------------------------------------------------------------------
# 6. Laplacian
# --------------------------------------------------------------------------


def test_laplacian(dec_hier):
    for level in range(dec_hier.n_levels()):
        L = dec_hier.laplacian(level)
        n = dec_hier.sizes()[level]
        assert sp.isspmatrix_csr(L) and L.dtype == np.float64 and L.shape == (n, n)
        assert abs(L - L.T).max() == 0
        np.testing.assert_allclose(L.diagonal(), 1.0)
        # off-diagonal pattern == the mesh's edges, degree = A.1
        u, _ = _edge_counts(dec_hier.faces[level])
        A = sp.coo_matrix((np.ones(len(u)), (u[:, 0], u[:, 1])), shape=(n, n)).tocsr()
        A = A + A.T
        deg = np.asarray(A.sum(axis=1)).ravel()
        off = L - sp.identity(n)
        np.testing.assert_array_equal(np.diff(off.tocsr().indptr), deg)
        expected = -(sp.diags(1 / np.sqrt(deg)) @ A @ sp.diags(1 / np.sqrt(deg)))
        assert abs(off - expected).max() < 1e-15
        # D^{1/2} 1 is in the null space
        assert np.max(np.abs(L @ np.sqrt(deg))) < 1e-12

    # spectrum of the coarsest level in [0, 2]; zero-multiplicity = #components
    L = dec_hier.laplacian(4).toarray()
    ev = np.linalg.eigvalsh(L)
    assert ev.min() > -1e-10 and ev.max() < 2 + 1e-10
    comps = _n_components(dec_hier.faces[4], dec_hier.sizes()[4])
    assert np.sum(ev < 1e-9) == comps
    # largest eigenvalue of the finest level, by Lanczos
    lmax = spla.eigsh(dec_hier.laplacian(0), k=1, which="LA", return_eigenvectors=False,
                      tol=1e-8)[0]
    assert 1.0 < lmax <= 2 + 1e-8


def test_neighbours_match_laplacian(hier):
    rng = np.random.default_rng(0)
    for level in (0, hier.n_levels() - 1):
        n = hier.sizes()[level]
        idx, w = hier.neighbours(level)
        L = hier.laplacian(level)
        deg = np.diff(L.indptr) - 1
        assert idx.dtype == np.int64 and w.dtype == np.float32
        assert idx.shape == w.shape == (n, deg.max())
        assert idx.min() >= 0 and idx.max() < n
        pad = np.arange(idx.shape[1])[None, :] >= deg[:, None]
        assert np.all(w[pad] == 0) and np.all(idx[pad] == np.repeat(np.arange(n), idx.shape[1]).reshape(n, -1)[pad])
        assert np.all(w[~pad] < 0)
        x = rng.normal(size=(n, 5))
        y = np.einsum("vk,vkc->vc", w.astype(np.float64), x[idx])
        ref = (L - sp.identity(n)) @ x
        np.testing.assert_allclose(y, ref, rtol=0, atol=1e-6 * np.abs(ref).max())


# --------------------------------------------------------------------------
# 7. Determinism, persistence, cache
# --------------------------------------------------------------------------


def _assert_same(h1: MeshHierarchy, h2: MeshHierarchy):
    assert h1.n_levels() == h2.n_levels()
    for name in ("vertices", "faces", "down", "up_index", "up_weight"):
        a, b = getattr(h1, name), getattr(h2, name)
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and x.shape == y.shape
            assert x.tobytes() == y.tobytes(), name


def test_deterministic(dec_mesh, dec_hier):
    V, F = dec_mesh
    _assert_same(build_hierarchy(V.copy(), F.copy(), n_down=4), dec_hier)


def test_save_load_roundtrip(dec_hier, tmp_path):
    p = tmp_path / "h.npz"
    dec_hier.save(p)
    with np.load(p, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    _assert_same(MeshHierarchy.load(p), dec_hier)


def test_cached_hierarchy(tmp_path):
    V, F = _grid_mesh(21)
    h1 = cached_hierarchy(V, F, tmp_path, n_down=3)
    files = sorted(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"
    assert hierarchy_cache_key(V, F, 3) in files[0].name
    mtime = files[0].stat().st_mtime_ns
    h2 = cached_hierarchy(V + 1e-9, F, tmp_path, n_down=3)  # same key after rounding
    assert files[0].stat().st_mtime_ns == mtime and len(list(tmp_path.iterdir())) == 1
    _assert_same(h1, h2)
    _assert_same(h1, build_hierarchy(V, F, n_down=3))
    assert hierarchy_cache_key(V, F, 2) != hierarchy_cache_key(V, F, 3)
    assert hierarchy_cache_key(V + 1e-3, F, 3) != hierarchy_cache_key(V, F, 3)


def test_cached_decimation_is_decimate_qem_stored_once_per_exact_input(tmp_path, monkeypatch):
    import capenet.mesh.hierarchy as H

    V, F = _grid_mesh(21)
    keep, nf = cached_decimation(V, F, 200, tmp_path)
    ref = decimate_qem(V, F, 200)
    assert np.array_equal(keep, ref[0]) and np.array_equal(nf, ref[1]) and keep.dtype == nf.dtype == np.int64
    (f,) = tmp_path.iterdir()
    # a second call reads the file: it never decimates again
    monkeypatch.setattr(H, "decimate_qem", lambda *a: (_ for _ in ()).throw(AssertionError("decimated again")))
    keep2, nf2 = cached_decimation(V, F, 200, tmp_path)
    assert np.array_equal(keep2, keep) and np.array_equal(nf2, nf)
    # another target or a moved vertex (even by 1e-12 m) is another input
    monkeypatch.undo()
    cached_decimation(V, F, 150, tmp_path)
    V2 = V.copy()
    V2[0, 0] += 1e-12
    cached_decimation(V2, F, 200, tmp_path)
    assert len(list(tmp_path.iterdir())) == 3
