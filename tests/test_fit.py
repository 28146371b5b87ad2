"""Dressing another topology through a fitted correspondence (pure core, no bpy)."""
import dataclasses
import os

import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES
from cape_addon.core.fit import fit_correspondence
from cape_addon.core.geometry import closest_points_on_mesh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def test_fit_reproduces_a_linear_field_exactly(body, remeshed):
    """Barycentric weights of the closest point on the aligned body reproduce a field linear in
    position exactly: each target vertex gets the field at its closest point (the nearest
    vertex of the closest triangle instead is up to a millimetre off here)."""
    from cape_addon.core.fit import align_body

    joints = {n: remeshed.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    args = (remeshed.vertices, remeshed.faces, joints, remeshed.weights, list(SMPL_JOINT_NAMES))
    fit = fit_correspondence(body, body.topology_hash, *args, register=False, shape_space=False)  # onto the aligned body itself
    Va = align_body(body, joints, remeshed.vertices, remeshed.weights, list(SMPL_JOINT_NAMES))[0]
    A = np.array([[0.02, -0.01, 0.03], [0.01, 0.04, -0.02], [-0.03, 0.02, 0.01]])
    b = np.array([0.001, -0.002, 0.003])
    tri, bary, _ = closest_points_on_mesh(remeshed.vertices, Va, body.faces)
    closest = np.einsum("vk,vkd->vd", bary, Va[body.faces[tri]])
    got = fit.interpolate(Va @ A.T + b, body.faces)
    err = np.linalg.norm(got - (closest @ A.T + b), axis=1)[fit.valid]
    assert err.max() < 1e-6, f"{err.max() * 1000:.4f} mm"  # metres
    assert np.abs(got[fit.valid]).max() > 0.01  # a field, not zeros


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


def test_the_shape_space_fit_recovers_a_known_shape(body):
    """The linear route: a target that is the bundle body moved along its shape space (and set
    in centimetres) gives back the coefficients, and the shaped body lands on it."""
    from cape_addon.core.fit import align_body, fit_shape

    c = np.array([0.9, -0.6, 0.4, 0.3, -0.15, 0.1, 0.0, 0.0, 0.05, 0.0]) * body.shape_sd
    target = (body.vertices + np.einsum("k,kvd->vd", c, body.shape_directions)) * 100.0
    joints = {n: body.joints[i] * 100.0 for i, n in enumerate(SMPL_JOINT_NAMES)}
    Va, Mv, (s, _, _) = align_body(body, joints)
    shaped, got = fit_shape(Va, Mv, body, target, body.faces, scale=s)
    assert abs(s - 100.0) < 1e-6
    # within the prior's pull and the point-to-plane slack: the large coefficients to a few %
    np.testing.assert_allclose(got[:4], c[:4], rtol=0.1)
    before = np.linalg.norm(Va - target, axis=1).mean()
    after = np.linalg.norm(shaped - target, axis=1).mean()
    assert after < 0.15 * before, (before, after)


def test_carried_displacements_keep_their_side_of_the_surface():
    """Whatever the stretch of a bone's map, a displacement that leaves the bundle body outward
    arrives outward on the target, by the same normal amount scaled; its tangential part is
    the bone map's."""
    from cape_addon.core.fit import _outward_preserving

    rng = np.random.default_rng(1)
    M = np.eye(3) + 0.4 * rng.normal(size=(500, 3, 3))
    nb, nt = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    d = rng.normal(size=(500, 3))
    out = np.einsum("vij,vj->vi", _outward_preserving(M, nb, nt), d)
    plain = np.einsum("vij,vj->vi", M, d)
    alpha = np.linalg.norm(np.einsum("vij,vi->vj", M, nt), axis=1)
    np.testing.assert_allclose((out * nt).sum(1), alpha * (d * nb).sum(1), atol=1e-9)
    tangential = lambda x: x - (x * nt).sum(1, keepdims=True) * nt  # noqa: E731
    np.testing.assert_allclose(tangential(out), tangential(plain), atol=1e-9)
    assert ((np.sign((out * nt).sum(1)) == np.sign((d * nb).sum(1)))).all()
    assert (np.sign((plain * nt).sum(1)) != np.sign((d * nb).sum(1))).mean() > 0.1  # M alone flips sides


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


#: anny phenotypes far from the default body (adults at the extremes of gender, weight, muscle,
#: age and height; none of them is one the body asset's shape space was made from,
#: capenet.body.anny_body.SHAPE_PHENOTYPES)
FAR_BODIES = {"heavy woman": {"gender": 1.0, "weight": 1.0, "muscle": 0.0},
              "slim short man": {"gender": 0.0, "weight": 0.0, "height": 0.0},
              "heavy old man": {"gender": 0.0, "weight": 1.0, "age": 1.0, "height": 1.0},
              "tall thin young woman": {"gender": 1.0, "weight": 0.1, "height": 1.0, "age": 0.55, "proportions": 1.0}}


def test_bodies_of_other_shapes_are_dressed_whole(body, anny_cache):
    """Fit v2: on phenotypes far from the default body (remeshed to another topology), the
    share of clothed vertices per region (moved more than 2 mm at the rest pose) is at least
    95 % of the default body's in every region an outfit covers, in every outfit, and no
    clothing points into the body. Both routes of the registration are measured on the heavy
    woman: the skeleton alignment alone leaves her torso half bare; the linear shape space alone
    dresses it; the shape space then the smooth ICP (the default) lands closest to her surface.
    One body is fitted again in centimetres with Y up."""
    pytest.importorskip("anny")
    from capenet.body.anny_body import build_default_body
    from capenet.body.standins import remesh
    from cape_addon.core.bundle import load_bundle
    from cape_addon.core.dressing import clamp_outside, rest_pose_features
    from cape_addon.core.fit import REGIONS
    from cape_addon.core.geometry import vertex_normals
    from cape_addon.core.runtime import Decoder, outfit_one_hot

    b = load_bundle(os.path.join(ROOT, "models", "cape-anny-default"))
    dec = Decoder(b)
    feats = rest_pose_features(len(b.condition_joints))
    offsets = {o: clamp_outside(dec.decode(np.zeros((1, b.latent_size), np.float32), feats, outfit_one_hot(b, o)),
                                b.body.normals) for o in b.outfits}

    def shares(target, unit=1.0, **route):  # unit: metres per mesh unit
        joints = {n: target.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
        fit = fit_correspondence(b.body, b.body.topology_hash, target.vertices, target.faces, joints, target.weights,
                                 list(SMPL_JOINT_NAMES), **route)
        own = target.weights.argmax(1)
        n = vertex_normals(target.vertices, target.faces)
        out = {}
        for o, off in offsets.items():
            d = fit.transfer(off, b.body.faces)[0]
            moved = np.linalg.norm(d, axis=1) > 2e-3 / unit
            assert (np.einsum("vk,vk->v", d[moved], n[moved]) < -1e-3 / unit).mean() == 0.0, o  # nothing inward
            out[o] = {r: moved[np.isin(own, [SMPL_JOINT_NAMES.index(j) for j in js])].mean() for r, js in REGIONS.items()}
        return out, fit

    ref, _ = shares(remesh(b.body, 12000))
    short = []
    for name, phenotype in FAR_BODIES.items():
        target = remesh(build_default_body(phenotype), 12000)
        got, fit = shares(target)
        # the regions the outfit covers on the default body (a sleeve or leg that ends half-way
        # covers another share of a region whose skin weights reach elsewhere on another body:
        # the hem lands at the same place along the bone, measured apart in docs/user-guide.md)
        short += [(name, o, r, round(got[o][r] / ref[o][r], 3)) for o in offsets for r in REGIONS
                  if ref[o][r] >= 0.85 and got[o][r] < 0.95 * ref[o][r]]
        assert set(fit.info["regions"]) == set(REGIONS) and fit.info["registered"]
        assert len(fit.info["shape_coefficients_mm"]) == len(b.body.shape_sd)
        if name == "heavy woman":
            # displacements carried in the registered surface's own frame: the bundle body's
            # outward normal arrives along the target's (torso, 5th percentile of the cosine:
            # 0.93; turned with the surface's normal from the aligned body's 0.88, the bones'
            # maps alone 0.86)
            moved = fit.transfer(0.005 * b.body.normals[None], b.body.faces)[0]
            n = vertex_normals(target.vertices, target.faces)
            torso = fit.valid & np.isin(target.weights.argmax(1), [SMPL_JOINT_NAMES.index(j) for j in REGIONS["torso"]])
            cos = (moved[torso] * n[torso]).sum(1) / np.linalg.norm(moved[torso], axis=1)
            assert np.percentile(cos, 5) > 0.9 and cos.mean() > 0.96, (np.percentile(cos, 5), cos.mean())
            torso_share = lambda g: g["longlong"]["torso"] / ref["longlong"]["torso"]  # noqa: E731
            bones, _ = shares(target, register=False, shape_space=False)
            linear, _ = shares(target, register=False)
            _, icp = shares(target, shape_space=False)
            assert torso_share(bones) < 0.7 and torso_share(linear) > 0.95, (torso_share(bones), torso_share(linear))
            residual = lambda f: f.info["regions"]["torso"]["residual_mm"]  # noqa: E731
            # measured 4.8 mm after both steps, 10.2 after the ICP alone, 8.2 after the shape space alone
            assert residual(fit) < 0.6 * residual(icp), (residual(fit), residual(icp))
        if name == "slim short man":  # the same body in centimetres, Y up: the same clothed shares
            C = 100.0 * np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
            cm = dataclasses.replace(target, vertices=target.vertices @ C.T, joints=target.joints @ C.T)
            got_cm, _ = shares(cm, unit=0.01)
            assert all(abs(got_cm[o][r] - got[o][r]) < 0.005 for o in offsets for r in REGIONS), (got_cm, got)
    assert not short, short
