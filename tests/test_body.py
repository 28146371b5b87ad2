"""The open default body: SMPL-style skeleton on anny, skinning in numpy."""
import numpy as np
import pytest

from cape_addon.core.body import (
    CONDITION_JOINT_NAMES, SMPL_JOINT_NAMES, SMPL_PARENTS, Body, mirror_smpl_pose, pose_features, smpl_pose,
    smpl_pose_to_rotmats,
)
from cape_addon.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}



POSES = {
    "arm_raise": smpl_pose(L_Shoulder=[0, 0, 1.2], R_Shoulder=[0, 0, 0.4]),
    "knee_bend": smpl_pose(L_Hip=[-0.9, 0, 0], L_Knee=[1.6, 0, 0]),
    "twist": smpl_pose(Spine1=[0, 0.4, 0], Spine2=[0, 0.3, 0.1], Spine3=[0.1, 0.3, 0], Neck=[0.2, -0.5, 0]),
    "mixed": smpl_pose(L_Elbow=[0, -1.3, 0], R_Collar=[0, 0, 0.3], R_Hip=[0.3, 0.2, 0.4], Pelvis=[0.1, 0.8, 0.0]),
}


def mirror_map(body):
    from scipy.spatial import cKDTree

    d, idx = cKDTree(body.vertices).query(body.vertices * [-1, 1, 1])
    assert d.max() < 1e-6
    return idx


def test_asset_structure(body):
    assert body.n_vertices == 13718 and body.faces.shape == (27420, 3)
    assert body.joint_names == SMPL_JOINT_NAMES
    assert tuple(body.parents) == SMPL_PARENTS
    assert np.allclose(body.weights.sum(1), 1.0, atol=1e-5)
    assert (body.weights.max(1) > 0).all()
    # every joint drives some skin
    assert (body.weights.max(0) > 0.4).all()
    assert set(CONDITION_JOINT_NAMES) <= set(body.joint_names)


def test_rest_pose_is_a_t_pose_standing_on_the_floor(body):
    j = body.joints
    assert abs(body.vertices[:, 2].min()) < 1e-6
    assert 1.55 < body.vertices[:, 2].max() < 1.75  # height
    for side in ("L", "R"):
        s, e, w = (j[J[f"{side}_{n}"]] for n in ("Shoulder", "Elbow", "Wrist"))
        assert abs(e[2] - s[2]) < 0.01 and abs(w[2] - s[2]) < 0.01, "arms horizontal"
        assert abs(e[1] - s[1]) < 0.01 and abs(w[1] - s[1]) < 0.01, "arms sideways, not forward"
    assert j[J["L_Wrist"], 0] > j[J["L_Elbow"], 0] > j[J["L_Shoulder"], 0] > 0  # +X is the body's left
    assert j[J["Head"], 2] > j[J["Neck"], 2] > j[J["Spine3"], 2] > j[J["Spine2"], 2] > j[J["Spine1"], 2] > j[J["Pelvis"], 2]
    assert j[J["L_Knee"], 2] < j[J["L_Hip"], 2] and j[J["L_Ankle"], 2] < j[J["L_Knee"], 2]


@pytest.mark.parametrize("name", sorted(POSES))
def test_lbs_finite_and_preserves_bone_lengths(body, name):
    V, joints = body.pose(body.smpl_pose_to_rotmats(POSES[name]))
    assert V.shape == (1, body.n_vertices, 3) and np.isfinite(V).all()
    rest_len = np.linalg.norm(body.joints[1:] - body.joints[body.parents[1:]], axis=1)
    posed_len = np.linalg.norm(joints[0, 1:] - joints[0, body.parents[1:]], axis=1)
    np.testing.assert_allclose(posed_len, rest_len, atol=1e-9)
    assert np.abs(V - body.vertices).max() > 0.05  # the pose did something


def test_identity_pose_gives_the_rest_mesh(body):
    V, joints = body.pose(body.smpl_pose_to_rotmats(np.zeros(72)))
    np.testing.assert_allclose(V[0], body.vertices, atol=1e-12)
    np.testing.assert_allclose(joints[0], body.joints, atol=1e-12)


@pytest.mark.parametrize("name", sorted(POSES))
def test_mirrored_poses_give_mirrored_meshes(body, name):
    m = mirror_map(body)
    V, _ = body.pose(body.smpl_pose_to_rotmats(POSES[name]))
    Vm, _ = body.pose(body.smpl_pose_to_rotmats(mirror_smpl_pose(POSES[name])))
    np.testing.assert_allclose(Vm[0], (V[0] * [-1, 1, 1])[m], atol=1e-5)
    assert not np.allclose(V[0], Vm[0], atol=1e-3)  # an asymmetric pose really is asymmetric


def test_smpl_pose_semantics(body):
    """SMPL conventions: +z at the left shoulder raises the left arm, +x at the knee folds the
    shin backwards, +y at the pelvis turns the body to its left."""
    j0 = body.joints
    _, j = body.pose(body.smpl_pose_to_rotmats(POSES["arm_raise"]))
    assert j[0, J["L_Wrist"], 2] > j0[J["L_Wrist"], 2] + 0.3
    assert j[0, J["R_Wrist"], 2] < j0[J["R_Wrist"], 2] - 0.1  # +z on the right lowers it (mirror image)
    _, j = body.pose(body.smpl_pose_to_rotmats(smpl_pose(L_Knee=[1.5, 0, 0])))
    assert j[0, J["L_Ankle"], 1] > j0[J["L_Ankle"], 1] + 0.3  # backwards is +Y (the body faces -Y)
    _, j = body.pose(body.smpl_pose_to_rotmats(smpl_pose(Pelvis=[0, np.pi / 2, 0])))
    # quarter turn to the left about the vertical: the left hand moves to the back
    assert j[0, J["L_Wrist"], 1] > 0.5


def test_rotation_roundtrip_and_pose_features():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(50, 3))
    aa *= (rng.uniform(0, np.pi, 50) / np.linalg.norm(aa, axis=1))[:, None]
    R = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-10)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    Rb = smpl_pose_to_rotmats(rng.normal(size=(3, 72)) * 0.3, np.eye(3))
    f = pose_features(Rb)
    assert f.shape == (3, 126)
    np.testing.assert_allclose(f[:, :9].reshape(3, 3, 3), Rb[:, 1], atol=1e-6)  # L_Hip first, row-major


def test_regenerating_the_body_is_deterministic(body, tmp_path, anny_cache):
    """`make body` rebuilds the committed asset from anny's bundled data: the geometry exactly,
    the shape space to float32 round-off."""
    pytest.importorskip("anny")
    from capenet.body.anny_body import build_body_asset

    out = tmp_path / "b.npz"
    build_body_asset().save(out)
    rebuilt = Body.load(out)
    for k in ("vertices", "joints", "weights", "faces", "parents"):
        np.testing.assert_array_equal(getattr(rebuilt, k), getattr(body, k), err_msg=k)
    # the shape space comes out of an eigen-solve, whose last bits depend on the CPU's BLAS, and a
    # direction whose two largest components are nearly opposite can come out with the other sign
    # (measured: the 8th on one machine); the fit does not depend on a direction's sign
    D, R = body.shape_directions.reshape(10, -1), rebuilt.shape_directions.reshape(10, -1)
    R = R * np.sign((D * R).sum(1))[:, None]
    np.testing.assert_allclose(R, D, atol=1e-5)
    np.testing.assert_allclose(rebuilt.shape_sd, body.shape_sd, rtol=1e-5)
    assert body.shape_directions.shape == (10, body.n_vertices, 3)
    np.testing.assert_allclose(np.linalg.norm(body.shape_directions.reshape(10, -1), axis=1), 1.0, atol=1e-5)


def test_bad_body_assets_are_refused(body, tmp_path):
    from cape_addon.core.npzio import load_npz, save_npz

    good = load_npz(__import__("tests.conftest", fromlist=["BODY_PATH"]).BODY_PATH)
    cases = {
        "nan": ("vertices", lambda a: np.where(np.arange(a.shape[0])[:, None] == 5, np.nan, a), "NaN"),
        "weights": ("weights", lambda a: a * 2, "sum to 1"),
        "faces": ("faces", lambda a: a + 100000, "index outside"),
        "shape space": ("shape_directions", lambda a: a[:, :100], "shape_directions must be"),
        "shape nan": ("shape_sd", lambda a: a * np.nan, "shape space must be finite"),
    }
    for case, (key, f, msg) in cases.items():
        d = dict(good)
        d[key] = f(d[key])
        p = tmp_path / f"{case}.npz"
        save_npz(p, d)
        with pytest.raises(ValueError, match=msg):
            Body.load(p)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable npz"):
        Body.load(tmp_path / "junk.npz")


def test_quad_split_round_trip_and_refusals(tmp_path):
    """The bundled diagonal choice reproduces the asset's triangles from anny's quads, whatever the
    CPU's rounding; a split is recovered from its triangles, and foreign quads are refused."""
    from capenet.body.anny_body import canonical_triangles, quad_split_of, save_quad_split, split_quads

    rng = np.random.default_rng(0)
    quads = rng.permutation(400).reshape(100, 4)
    split = rng.integers(0, 2, 100).astype(np.uint8)
    tris = split_quads(quads, split)
    assert tris.shape == (200, 3)
    a, b, c, d = quads[0]
    assert tris[:2].tolist() == ([[a, b, c], [c, d, a]] if split[0] == 0 else [[a, b, d], [d, b, c]])
    np.testing.assert_array_equal(quad_split_of(quads, tris), split)
    bad = tris.copy()
    bad[7] = bad[7][::-1]
    with pytest.raises(ValueError, match="not a split of these quads"):
        quad_split_of(quads, bad)
    p = tmp_path / "split.npz"
    save_quad_split(quads, tris, p)
    np.testing.assert_array_equal(canonical_triangles(quads, p), tris)
    with pytest.raises(ValueError, match="other quads"):
        canonical_triangles(quads[::-1], p)


def test_committed_split_gives_the_committed_triangles(body):
    """The shipped split (models/bodies/anny_quad_split.npz) turns anny's quads into exactly the
    asset's triangles: the quads are the triangle pairs' outlines (no anny needed)."""
    from capenet.body.anny_body import QUAD_SPLIT_PATH, split_quads
    from cape_addon.core.npzio import load_npz

    split = load_npz(QUAD_SPLIT_PATH)["split"]
    pairs = body.faces.reshape(-1, 2, 3)
    # rebuild each quad a b c d from its two triangles: split 0 = (a b c)(c d a), 1 = (a b d)(d b c)
    quads = np.where(split[:, None] == 0,
                     np.stack([pairs[:, 0, 0], pairs[:, 0, 1], pairs[:, 0, 2], pairs[:, 1, 1]], 1),
                     np.stack([pairs[:, 0, 0], pairs[:, 0, 1], pairs[:, 1, 2], pairs[:, 0, 2]], 1))
    np.testing.assert_array_equal(split_quads(quads, split), body.faces)
    assert 0.3 < split.mean() < 0.7  # both diagonals occur: a real choice, not a constant
