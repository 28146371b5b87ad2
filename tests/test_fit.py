"""Dressing another topology through a fitted correspondence (pure core, no bpy)."""
import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES
from cape_addon.core.fit import fit_correspondence
from cape_addon.core.geometry import closest_points_on_mesh


@pytest.fixture(scope="module")
def remeshed(body):
    from capenet.body.standins import remesh

    return remesh(body, 6890)


def test_closest_points_on_mesh_is_exact_on_the_body(body):
    rng = np.random.default_rng(0)
    P = body.vertices[rng.choice(body.n_vertices, 300, replace=False)] + rng.normal(scale=0.01, size=(300, 3))
    tri, bary, dist = closest_points_on_mesh(P, body.vertices, body.faces)
    T = body.vertices[body.faces]
    # brute force over every triangle for a few points
    from cape_addon.core.geometry import closest_point_barycentric

    for i in range(0, 300, 37):
        w = closest_point_barycentric(np.broadcast_to(P[i], (len(T), 3)), T[:, 0], T[:, 1], T[:, 2])
        q = np.einsum("tk,tkd->td", w, T)
        assert abs(np.linalg.norm(q - P[i], axis=1).min() - dist[i]) < 1e-9
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1)


def test_remeshed_stand_in_is_a_new_topology_on_the_same_surface(body, remeshed):
    assert remeshed.n_vertices == 6890 and remeshed.topology_hash != body.topology_hash
    _, _, dist = closest_points_on_mesh(remeshed.vertices, body.vertices, body.faces)
    assert dist.max() < 1e-9  # on the surface
    from cape_addon.core.geometry import knn

    _, d2 = knn(remeshed.vertices, body.vertices, 1)
    assert np.median(np.sqrt(d2)) > 1e-3  # but not on the old vertices
    assert np.allclose(remeshed.weights.sum(1), 1)


def test_fit_carries_displacements_onto_the_remeshed_body(body, remeshed):
    joints = {n: remeshed.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    fit = fit_correspondence(body, body.topology_hash, remeshed.vertices, remeshed.faces, joints,
                             remeshed.weights, list(SMPL_JOINT_NAMES))
    # invalid: the clothing-free regions (head, hands, feet) and a few folds of the face
    assert fit.info["too_far"] + fit.info["normals_disagree"] < 0.03 * remeshed.n_vertices, fit.info
    torso = remeshed.weights[:, [SMPL_JOINT_NAMES.index(n) for n in ("Spine1", "Spine2", "L_Hip", "L_Knee", "L_Elbow")]].sum(1) > 0.5
    assert fit.valid[torso].mean() > 0.99
    # a smooth clothing-like field: the target clothed surface lies on the source clothed surface
    rng = np.random.default_rng(1)
    d = 0.02 * np.sin(3 * body.vertices[:, [2, 0, 1]] + rng.uniform(0, 6, 3))[None]
    got = fit.transfer(d, body.faces)[0]
    clothed_src = body.vertices + d[0]
    tri, _, dist = closest_points_on_mesh(remeshed.vertices + got, clothed_src, body.faces)
    ok = fit.valid
    assert dist[ok].mean() < 1e-3 and np.percentile(dist[ok], 99) < 4e-3
    assert (got[~fit.valid] == 0).all()


def test_fit_in_other_units_and_axes(body, remeshed):
    """A target in centimetres, Y up: the fit absorbs the similarity, displacements follow."""
    C = 100.0 * np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    V = remeshed.vertices @ C.T
    joints = {n: C @ remeshed.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    fit = fit_correspondence(body, body.topology_hash, V, remeshed.faces, joints)
    ref = fit_correspondence(body, body.topology_hash, remeshed.vertices, remeshed.faces,
                             {n: remeshed.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)})
    d = np.zeros((1, body.n_vertices, 3))
    d[0, :, 2] = 0.01
    np.testing.assert_allclose(fit.transfer(d, body.faces)[0], ref.transfer(d, body.faces)[0] @ C.T, atol=1e-4)
    np.testing.assert_array_equal(fit.valid, ref.valid)


def test_fit_follows_a_taller_heavier_body(body, anny_cache):
    """Per-bone scaling: the aligned bundle body lands on a body of other proportions."""
    pytest.importorskip("anny")
    from capenet.body.anny_body import build_default_body
    from capenet.body.standins import remesh
    from cape_addon.core.fit import align_body

    other = remesh(build_default_body({"height": 0.75, "weight": 0.8}), 6000)
    joints = {n: other.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    Va, _, _ = align_body(body, joints, other.vertices, other.weights, list(SMPL_JOINT_NAMES))
    _, _, dist = closest_points_on_mesh(other.vertices, Va, body.faces)
    _, _, dist0 = closest_points_on_mesh(other.vertices, body.vertices, body.faces)
    assert np.median(dist) < 0.01 and np.median(dist) < 0.3 * np.median(dist0)


def test_a_mesh_the_body_does_not_fit_is_refused(body):
    """A rigged box is no body: the fit would dress none of its vertices, so it is refused with
    the counts of why."""
    from cape_addon.core.fit import FitError

    lo, hi = body.vertices.min(0), body.vertices.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    joints = {n: body.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    with pytest.raises(FitError, match=r"fits only 0 of the mesh's 8 vertices \(8 farther than"):
        fit_correspondence(body, body.topology_hash, corners, faces, joints)
