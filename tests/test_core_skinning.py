"""Linear blend skinning as Blender's Armature modifier does it, and the posed-space Keep Outside
(cape_addon.core.skinning), against the body's own skinning (cape_addon.core.body.skin)."""
import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES, forward_kinematics, skin
from cape_addon.core.bonemap import required_joints
from cape_addon.core.bundle import load_bundle
from cape_addon.core.dressing import Dresser
from cape_addon.core.geometry import vertex_normals
from cape_addon.core.motion import demo_motion
from cape_addon.core.runtime import outfit_one_hot, sample_z
from cape_addon.core.skinning import Skin

from tests.test_core_dressing import BUNDLE, bone_matrices, random_rotations


@pytest.fixture(scope="module")
def bundle():
    return load_bundle(BUNDLE)


@pytest.fixture(scope="module")
def posed_frames(bundle):
    body = bundle.body
    poses, _ = demo_motion(30, 60)
    R = body.smpl_pose_to_rotmats(poses[::6])
    rolls = random_rotations(24, 3)
    arm_rot = random_rotations(1, 4)[0]
    rest, posed = bone_matrices(body, R, rolls, arm_rot)
    A = np.eye(4)
    A[:3, :3] = arm_rot
    return R, rest, posed, A


def test_skin_poses_the_mesh_as_the_body_skins_itself_whatever_the_bone_rolls(bundle, posed_frames):
    body = bundle.body
    R, rest, posed, A = posed_frames
    s = Skin(body.weights, np.stack([rest[n] for n in SMPL_JOINT_NAMES]), A, body.vertices, body.faces)
    want = skin(body.vertices, body.weights, forward_kinematics(body.joints, body.parents, R))
    np.testing.assert_allclose(s.pose(posed), want, atol=1e-5)  # float32
    rest_pose = np.stack([rest[n] for n in SMPL_JOINT_NAMES])[None]
    np.testing.assert_allclose(s.pose(rest_pose)[0], body.vertices, atol=1e-6)


def test_unweighted_vertices_stay_and_weights_are_normalised(bundle, posed_frames):
    body = bundle.body
    _, rest, posed, A = posed_frames
    W = body.weights * 3.0
    W[:10] = 0.0
    s = Skin(W, np.stack([rest[n] for n in SMPL_JOINT_NAMES]), A, body.vertices, body.faces)
    P = s.pose(posed)
    np.testing.assert_allclose(P[:, :10], np.broadcast_to(body.vertices[:10], P[:, :10].shape), atol=1e-6)
    ref = Skin(body.weights, np.stack([rest[n] for n in SMPL_JOINT_NAMES]), A, body.vertices, body.faces).pose(posed)
    np.testing.assert_allclose(P[:, 10:], ref[:, 10:], atol=1e-6)
    with pytest.raises(ValueError, match="finite"):
        Skin(W[:5], np.stack([rest[n] for n in SMPL_JOINT_NAMES]), A, body.vertices, body.faces)


def _inside_fraction(s, offsets, posed, thresh=1e-3):
    bare = s.pose(posed)
    M = s.blend(posed)
    moved = np.einsum("bvij,bvj->bvi", M[..., :3], offsets.astype(np.float64))
    n = vertex_normals(bare, s.triangles)
    clothed = np.linalg.norm(offsets, axis=-1) > 1e-3
    return float(((np.einsum("bvi,bvi->bv", moved, n) < -thresh) & clothed).sum() / clothed.sum()), moved, n


def test_keep_outside_in_the_posed_frame_leaves_nothing_inside_and_changes_only_what_was_inside(bundle, posed_frames):
    body = bundle.body
    _, rest, posed, A = posed_frames
    s = Skin(body.weights, np.stack([rest[n] for n in SMPL_JOINT_NAMES]), A, body.vertices, body.faces)
    rng = np.random.default_rng(0)
    # tangential rest offsets (outside the rest body by the rest-normal test): posing puts some inside
    d = rng.normal(scale=0.01, size=(len(posed), len(body.vertices), 3))
    d -= np.einsum("bvi,vi->bv", d, body.normals)[..., None] * body.normals
    d += 0.0005 * body.normals
    before, _, _ = _inside_fraction(s, d, posed)
    assert before > 0.005  # ~1 % for these poses
    out = s.keep_outside(d, posed)
    after, moved, n = _inside_fraction(s, out, posed, thresh=1e-6)
    assert after == 0.0
    # vertices that were outside in the posed frame are untouched
    dn = np.einsum("bvij,bvj,bvi->bv", s.blend(posed)[..., :3], d, n)
    keep = dn >= 0
    np.testing.assert_allclose(out[keep], d[keep], atol=1e-7)
    assert (~keep).any()


def test_dresser_with_a_skin_keeps_decoded_cloth_outside_the_posed_body(bundle, posed_frames):
    body = bundle.body
    _, rest, posed, A = posed_frames
    bone_map = {j: j for j in required_joints(bundle.condition_joints)}
    d = Dresser(bundle, body.vertices, body.faces, bone_map, rest, A, skin=(list(SMPL_JOINT_NAMES), body.weights))
    assert d.pose_bones[:len(d.joints)] == [bone_map[j] for j in d.joints]
    assert sorted(d.pose_bones) == sorted(SMPL_JOINT_NAMES)
    P = posed[:, [SMPL_JOINT_NAMES.index(b) for b in d.pose_bones]]
    z, c = sample_z(3, bundle.latent_size), outfit_one_hot(bundle, bundle.outfits[0])
    feats = d.pose_features(P)
    plain = d.offsets(z, c, feats, posed=None)
    clamped = d.offsets(z, c, feats, posed=P)
    frac_plain, _, _ = _inside_fraction(d.skin, plain, P[:, d.skin_slots])
    frac, _, _ = _inside_fraction(d.skin, clamped, P[:, d.skin_slots], thresh=1e-6)
    assert frac == 0.0 and frac_plain >= frac
    np.testing.assert_allclose(d.offsets(z, c, feats, keep_outside=False, posed=P),
                               d.offsets(z, c, feats, keep_outside=False), atol=0)


def test_vertex_normals_by_padded_table_and_by_segmented_sum_match_a_plain_loop(bundle):
    """VertexNormals.soa sums each vertex's face normals through a padded (valence, V) table on
    ordinary meshes and by a segmented sum where one vertex has many faces; both must give the
    area-weighted normals of a plain per-face loop."""
    from cape_addon.core.geometry import VertexNormals

    def loop_normals(V, F):
        n = np.zeros_like(V)
        for a, b, c in F:
            fn = np.cross(V[b] - V[a], V[c] - V[a])
            n[a] += fn
            n[b] += fn
            n[c] += fn
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    rng = np.random.default_rng(5)
    body = bundle.body
    F = body.faces[:3000]
    V = body.vertices + rng.normal(0, 0.002, body.vertices.shape)
    fan_V = np.concatenate([[[0.0, 0.0, 0.0]], rng.normal(0, 1, (40, 3)) * [1, 1, 0.1]])
    fan_F = np.array([[0, 1 + i, 1 + (i + 1) % 40] for i in range(40)])  # vertex 0 in 40 faces
    for verts, faces, padded in ((V, F, True), (fan_V, fan_F, False)):
        vn = VertexNormals(faces, len(verts))
        assert (vn.table is not None) == padded
        got = vn.soa(np.stack([verts.T, verts.T + 0.01], axis=1))  # (3, 2, V)
        want = loop_normals(verts, faces)
        used = np.unique(faces)
        np.testing.assert_allclose(got[:, 0, used].T, want[used], atol=1e-9)
        np.testing.assert_allclose(got[:, 1, used].T, want[used], atol=1e-9)  # translation-invariant
        assert np.abs(got[:, :, np.setdiff1d(np.arange(len(verts)), used)]).max(initial=0) == 0
