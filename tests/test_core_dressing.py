"""The add-on's pure core between Blender and the decoder (no bpy): pose features from bone
matrices, frames and units, topology and bone-map checks, name-based bone maps."""
import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES, forward_kinematics, pose_features
from cape_addon.core.bonemap import auto_bone_map, required_joints
from cape_addon.core.bundle import load_bundle
from cape_addon.core.dressing import MAX_BAKE_FRAMES, Dresser, DressError, frame_range
from cape_addon.core.motion import demo_motion
from cape_addon.core.rotations import axis_angle_to_matrix

BUNDLE = __import__("tests.test_bundle", fromlist=["BUNDLE"]).BUNDLE


@pytest.fixture(scope="module")
def bundle():
    return load_bundle(BUNDLE)


def bone_matrices(body, rotmats, rolls, arm_rot=np.eye(3)):
    """Blender-like rest and posed bone matrices (armature space) for an SMPL-tree armature
    whose bones have arbitrary rest orientations (``rolls``: (J, 3, 3))."""
    T = forward_kinematics(body.joints, body.parents, rotmats)  # rest -> posed
    rest = np.tile(np.eye(4), (len(SMPL_JOINT_NAMES), 1, 1))
    rest[:, :3, :3] = arm_rot.T @ rolls
    rest[:, :3, 3] = body.joints @ arm_rot  # armature axes = arm_rot^T body axes
    posed = np.empty((len(rotmats),) + rest.shape)
    for b in range(len(rotmats)):
        G = np.eye(4)[None].repeat(len(rest), 0)
        G[:, :3, :3] = arm_rot.T @ T[b, :, :3, :3] @ arm_rot
        G[:, :3, 3] = T[b, :, :3, 3] @ arm_rot
        posed[b] = G @ rest
    return {n: rest[i] for i, n in enumerate(SMPL_JOINT_NAMES)}, posed


def random_rotations(n, seed):
    rng = np.random.default_rng(seed)
    return axis_angle_to_matrix(rng.normal(size=(n, 3)))


@pytest.mark.parametrize("seed", [0, 1])
def test_features_from_bones_equal_the_smpl_pose_whatever_the_roll_and_frame(bundle, seed):
    body = bundle.body
    poses, _ = demo_motion(30, 24)
    R = body.smpl_pose_to_rotmats(poses[::7])
    rolls = random_rotations(24, seed)
    arm_rot = random_rotations(1, seed + 10)[0]  # armature axes rotated against the mesh
    rest, posed = bone_matrices(body, R, rolls, arm_rot)
    A = np.eye(4)
    A[:3, :3] = arm_rot  # armature -> mesh: armature axes hold arm_rot^T v for a mesh vector v
    bone_map = {j: j for j in required_joints(bundle.condition_joints)}
    d = Dresser(bundle, body.vertices, body.faces, bone_map, rest, A)
    idx = [SMPL_JOINT_NAMES.index(j) for j in d.joints]
    got = d.pose_features(posed[:, idx])
    np.testing.assert_allclose(got, pose_features(R), atol=1e-6)


def test_mesh_in_centimetres_and_y_up_gets_offsets_in_its_own_units(bundle):
    body = bundle.body
    C = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # Z-up body -> a Y-up mesh
    mesh = 100.0 * body.vertices @ C.T
    bone_map = {j: j for j in required_joints(bundle.condition_joints)}
    rest = {n: np.eye(4) for n in SMPL_JOINT_NAMES}
    d_m = Dresser(bundle, body.vertices, body.faces, bone_map, rest, np.eye(4))
    d_cm = Dresser(bundle, mesh, body.faces, bone_map, rest, np.eye(4))
    assert abs(d_cm.scale - 0.01) < 1e-9
    feats = np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (1, 14))
    z = np.zeros(bundle.latent_size, np.float32)
    oh = np.eye(len(bundle.outfits), dtype=np.float32)[:1]
    a = d_m.offsets(z, oh, feats)
    b = d_cm.offsets(z, oh, feats)
    np.testing.assert_allclose(b, 100.0 * a @ C.T, atol=1e-4)
    np.testing.assert_allclose(d_cm.to_bundle(b[0]), a[0], atol=1e-6)


def test_topology_and_bone_map_errors(bundle):
    body = bundle.body
    full = {j: j for j in required_joints(bundle.condition_joints)}
    rest = {n: np.eye(4) for n in SMPL_JOINT_NAMES}
    with pytest.raises(DressError, match="mesh has 100 vertices"):
        Dresser(bundle, body.vertices[:100], body.faces[:10], full, rest, np.eye(4))
    with pytest.raises(DressError, match="not triangles"):
        Dresser(bundle, body.vertices, None, full, rest, np.eye(4))
    with pytest.raises(DressError, match="different triangle list"):
        Dresser(bundle, body.vertices, body.faces[:, [0, 2, 1]], full, rest, np.eye(4))
    partial = dict(full)
    del partial["R_Knee"]
    with pytest.raises(DressError, match="R_Knee not mapped"):
        Dresser(bundle, body.vertices, body.faces, partial, rest, np.eye(4))
    with pytest.raises(DressError, match="lacks: Neck → neck_01"):
        Dresser(bundle, body.vertices, body.faces, dict(full, Neck="neck_01"), rest, np.eye(4))
    bad = body.vertices.copy()
    bad[3, 0] = np.nan
    with pytest.raises(DressError, match="NaN"):
        Dresser(bundle, bad, body.faces, full, rest, np.eye(4))
    d = Dresser(bundle, body.vertices, body.faces, full, rest, np.eye(4))
    posed = np.tile(np.eye(4), (1, 15, 1, 1))
    posed[0, 3, 0, 0] = np.nan
    with pytest.raises(DressError, match="pose contains NaN"):
        d.pose_features(posed)


def test_frame_ranges():
    assert frame_range(-2, 2) == [-2, -1, 0, 1, 2]
    with pytest.raises(DressError, match="empty"):
        frame_range(5, 4)
    with pytest.raises(DressError, match=f"at most {MAX_BAKE_FRAMES}"):
        frame_range(1, MAX_BAKE_FRAMES + 1)
    with pytest.raises(DressError, match="leaves Blender's frames"):
        frame_range(1048570, 1048580)  # past Blender's last frame every key would hold the same pose


@pytest.mark.parametrize("style", ["{}", "m_avg_{}", "f_avg_{}", "smplx:{}"])
def test_bone_maps_detected_for_smpl_style_names(style):
    joints = required_joints(list(SMPL_JOINT_NAMES[1:15]))
    names = [style.format(j) for j in SMPL_JOINT_NAMES] + ["Root", "jaw"]
    if style.startswith("smplx"):
        smplx = {"Pelvis": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Spine3": "spine3", "Neck": "neck", "Head": "head"}
        names = [smplx.get(j) or ("left_" if j.startswith("L_") else "right_") + j[2:].lower() for j in SMPL_JOINT_NAMES]
    m = auto_bone_map(names, joints)
    assert set(m) == set(joints)
    assert m["L_Hip"].lower().endswith("l_hip") or m["L_Hip"] == "left_hip"
    assert len(set(m.values())) == len(m)


def test_blender_style_side_suffixes():
    m = auto_bone_map(["pelvis", "hip.L", "hip.R", "Knee_L", "knee_R", "spine1"], ["Pelvis", "L_Hip", "R_Hip", "L_Knee", "R_Knee", "Spine1"])
    assert m == {"Pelvis": "pelvis", "L_Hip": "hip.L", "R_Hip": "hip.R", "L_Knee": "Knee_L", "R_Knee": "knee_R", "Spine1": "spine1"}


def test_mpfb_rigs_are_recognised():
    from cape_addon.core.body import CONDITION_JOINT_NAMES
    from cape_addon.core.bonemap import MPFB_BONES

    joints = required_joints(list(CONDITION_JOINT_NAMES))
    rig = ["root", "pelvis.L", "pelvis.R", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02",
           "head", "upperleg01.L", "upperleg02.L", "lowerleg01.L", "upperleg01.R", "upperleg02.R", "lowerleg01.R",
           "clavicle.L", "shoulder01.L", "upperarm01.L", "upperarm02.L", "lowerarm01.L", "clavicle.R", "shoulder01.R",
           "upperarm01.R", "upperarm02.R", "lowerarm01.R"]
    m = auto_bone_map(rig, joints)
    assert m == {j: MPFB_BONES[j] for j in joints}
    assert m["R_Elbow"] == "lowerarm01.R" and m["Spine3"] == "spine01"


def test_keep_outside_removes_only_the_inward_normal_part():
    from cape_addon.core.dressing import clamp_outside

    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], np.float32)
    d = np.array([[[0.1, 0.2, -0.3], [0.4, 0.5, 0.6]]], np.float32)
    c = clamp_outside(d, n)
    assert np.allclose(c, [[[0.1, 0.2, 0.0], [0.4, 0.5, 0.6]]])
    assert (np.einsum("bvk,vk->bv", c, n) >= 0).all()


def test_dresser_keeps_cloth_outside_the_body_unless_told(bundle):
    from cape_addon.core.geometry import vertex_normals

    body = bundle.body
    bone_map = {j: j for j in required_joints(bundle.condition_joints)}
    rest = {n: np.eye(4) for n in SMPL_JOINT_NAMES}
    d = Dresser(bundle, body.vertices, body.faces, bone_map, rest, np.eye(4))
    feats = np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (2, 14))
    z = np.random.default_rng(1).standard_normal((2, bundle.latent_size)).astype(np.float32)
    oh = np.eye(len(bundle.outfits), dtype=np.float32)[[0, 3]]
    raw = d.offsets(z, oh, feats, keep_outside=False)
    out = d.offsets(z, oh, feats)
    n = vertex_normals(body.vertices, body.faces)
    assert (np.einsum("bvk,vk->bv", raw, n) < -1e-4).any()  # the network pushes some vertices in
    assert (np.einsum("bvk,vk->bv", out, n) > -1e-6).all()
    outward = np.einsum("bvk,vk->bv", raw, n) >= 0
    np.testing.assert_allclose(out[outward], raw[outward], atol=1e-6)


def test_garment_split_reads_the_decoded_clothing(body):
    """Top on the arms and the upper torso, bottom on the legs, skin where nothing is displaced;
    trouser legs from the code give bottom weights whatever the label."""
    from cape_addon.core.materials import face_garments, garment_weights

    J = {n: i for i, n in enumerate(body.joint_names)}
    W = body.weights
    disp = np.zeros((body.n_vertices, 3))
    # bare: head, hands and feet (from the wrists and ankles; the fingers alone, under 100 cm²
    # inside a glove of cloth, would count as cloth on the skin)
    cloth = (W[:, [J["Head"], J["L_Hand"], J["R_Hand"], J["L_Wrist"], J["R_Wrist"], J["L_Foot"], J["R_Foot"], J["L_Ankle"], J["R_Ankle"]]].sum(1) < 0.5)
    disp[cloth, 2] = 0.01
    top, bottom = garment_weights(body, disp)
    assert np.allclose(top + bottom, np.where(cloth, 1.0, 0.0))
    chest = (W[:, J["Spine3"]] > 0.6)
    shin = (W[:, J["L_Knee"]] > 0.8)
    forearm = (W[:, J["L_Elbow"]] > 0.8)
    assert (top[chest & cloth] > 0.99).all() and (bottom[shin & cloth] > 0.99).all() and (top[forearm & cloth] > 0.99).all()
    faces = face_garments(body.faces, top, bottom)
    assert set(np.unique(faces)) == {0, 1, 2}
    assert (faces[(W[body.faces, J["Head"]].mean(1) > 0.9)] == 0).all()
    # polygons of any size
    quads = [list(f) + [f[0]] for f in body.faces[:50]]
    np.testing.assert_array_equal(face_garments(quads, top, bottom), faces[:50])
    # nothing displaced: all skin
    t0, b0 = garment_weights(body, np.zeros_like(disp))
    assert t0.max() == 0 and b0.max() == 0


def test_cloth_touching_the_skin_is_cloth_not_a_skin_spot(body):
    """A small bare patch inside the clothing (the cloth within a millimetre of the skin there)
    counts as clothed, and a small clothed ring with skin all round counts as skin; a bare region
    that is not small (a band between top and bottom) or not enclosed (the forearms below a short
    sleeve) stays skin."""
    from cape_addon.core.geometry import components, mesh_edges, vertex_areas
    from cape_addon.core.materials import PATCH_MAX_M2, garment_weights

    J = {n: i for i, n in enumerate(body.joint_names)}
    W = body.weights
    X = body.vertices
    disp = np.zeros((body.n_vertices, 3))
    cloth = W[:, [J["Head"], J["L_Hand"], J["R_Hand"], J["L_Foot"], J["R_Foot"], J["L_Ankle"], J["R_Ankle"],
                  J["L_Wrist"], J["R_Wrist"], J["L_Elbow"], J["R_Elbow"], J["L_Knee"]]].sum(1) < 0.5  # short sleeves, the left leg bare below the knee
    disp[cloth, 2] = 0.006
    areas = vertex_areas(X, body.faces)
    # a spot on the left thigh: the vertices within 4 cm of one there (tens of cm², one patch)
    thigh = np.flatnonzero(cloth & (W[:, J["L_Hip"]] > 0.9))
    c = thigh[np.argmin(np.abs(X[thigh, 2] - np.median(X[thigh, 2])))]
    spot = cloth & (np.linalg.norm(X - X[c], axis=1) < 0.04)
    # a band round the waist, 4 cm high, between the top and the bottom
    pelvis = X[:, 2] - body.joints[J["Pelvis"], 2]
    arm = W[:, [J[n] for n in ("L_Collar", "R_Collar", "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")]].sum(1)
    band = cloth & (arm < 0.5) & (np.abs(pelvis - 0.12) < 0.02)
    disp[spot | band, 2] = 0.0004  # touching: within CLOTHED_M of the skin
    # a stray ring of cloth 2 cm high round the left shin, skin around it
    shin = W[:, J["L_Knee"]] > 0.9
    stray = shin & ~cloth & (np.abs(X[:, 2] - np.median(X[shin, 2])) < 0.01)
    disp[stray, 2] = 0.004
    edges = mesh_edges(body.faces)
    for patch in (spot, band, stray):
        assert len(np.unique(components(edges, patch)[patch])) == 1
    assert 1e-4 < areas[spot].sum() < PATCH_MAX_M2 < areas[band].sum()
    assert 1e-4 < areas[stray].sum() < PATCH_MAX_M2
    top, bottom = garment_weights(body, disp)
    worn = top + bottom
    assert (worn[spot] == 1.0).all()
    assert (worn[band] == 0.0).all() and (worn[stray] == 0.0).all()
    forearm = W[:, [J["L_Elbow"], J["R_Elbow"]]].sum(1) > 0.9
    assert (worn[forearm] == 0.0).all() and (worn[cloth & ~spot & ~band] == 1.0).all()


def test_components_label_each_patch_by_its_smallest_vertex():
    """Connected components of a selection over mesh edges, numpy only (against a breadth-first
    search on a random mesh-like graph)."""
    from cape_addon.core.geometry import components

    rng = np.random.default_rng(0)
    n = 400
    edges = np.concatenate([np.stack([np.arange(n - 1), np.arange(1, n)], 1)[rng.random(n - 1) < 0.7],
                            rng.integers(0, n, (60, 2))])
    select = rng.random(n) < 0.8
    lab = components(edges, select)
    nbrs = {i: set() for i in range(n)}
    for a, b in edges:
        if select[a] and select[b]:
            nbrs[a].add(b), nbrs[b].add(a)
    seen = {}
    for s in range(n):
        if select[s] and s not in seen:
            stack, comp = [s], {s}
            while stack:
                for w in nbrs[stack.pop()]:
                    if w not in comp:
                        comp.add(w), stack.append(w)
            for v in comp:
                seen[v] = min(comp)
    assert all(lab[v] == seen[v] for v in seen) and (lab[~select] == -1).all()


def test_enclosed_patches_are_small_and_bordered():
    """On a 1 m grid of 10 cm cells: a selected 2 × 2-vertex patch inside it is returned; a
    selected half of the grid (over the area limit) and a small island of its own are not."""
    from cape_addon.core.geometry import enclosed_patches, mesh_edges, vertex_areas

    n = 11
    ij = np.arange(n * n).reshape(n, n)
    quads = np.stack([ij[:-1, :-1], ij[1:, :-1], ij[1:, 1:], ij[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]], [[n * n, n * n + 1, n * n + 2]]])
    X = np.concatenate([np.stack(np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij"), -1).reshape(-1, 2),
                        [[2.0, 0.0], [2.05, 0.0], [2.0, 0.05]]])
    X = np.concatenate([X, np.zeros((len(X), 1))], 1)
    areas = vertex_areas(X, faces)
    patch = np.zeros(len(X), bool)
    patch[ij[3:5, 3:5].ravel()] = True
    half = np.zeros(len(X), bool)
    half[ij[:, 7:].ravel()] = True
    island = np.zeros(len(X), bool)
    island[n * n:] = True
    got = enclosed_patches(mesh_edges(faces), patch | half | island, areas, max_area=0.05)
    assert areas[island].sum() < 0.05 < areas[half].sum()
    np.testing.assert_array_equal(got, patch)


def test_a_rig_bone_with_both_ends_at_one_point_gets_no_rest_offset():
    """A rig joint at the same place as its chain child has no bone direction to align the
    bundle's to: it is left out (it was a rotation of NaN), while a bone turned 30° is kept."""
    from cape_addon.core.pose import rest_offsets

    bundle_joints = {"A": np.zeros(3), "B": np.array([0.0, 1.0, 0.0]), "C": np.array([0.0, 2.0, 0.0])}
    t = np.radians(30)
    rig = {"A": np.zeros(3), "B": np.array([np.sin(t), np.cos(t), 0.0])}
    rig["C"] = rig["B"].copy()  # the bone B → C has no length in the rig
    out = rest_offsets(bundle_joints, rig, {"A": "B", "B": "C"})
    assert set(out) == {"A"}
    np.testing.assert_allclose(out["A"] @ bundle_joints["B"], rig["B"], atol=1e-12)
