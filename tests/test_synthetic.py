"""Synthetic data: procedural motions, procedural garments on the default body, packed dataset."""
import os

import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES, forward_kinematics, skin, smpl_pose
from cape_addon.core.rotations import axis_angle_to_matrix
from capenet.data import garments as G
from capenet.data import motions as M
from capenet.data.layout import OUTFITS, read_dataset
from capenet.data.synthetic import (SyntheticSource, build_dataset, pose_dependence, rigid_baseline_error,
                                    style_pca_residual)

J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}



ARMS_DOWN = dict(L_Shoulder=[0, 0, -1.2], R_Shoulder=[0, 0, 1.2])
POSES = {
    "rest": smpl_pose(),
    "stand": smpl_pose(**ARMS_DOWN),
    "elbow_bent": smpl_pose(L_Elbow=[0, -1.4, 0], R_Elbow=[0, 1.4, 0]),  # T-pose arms, forearms forwards
    "arms_up": smpl_pose(L_Shoulder=[0, 0, 1.35], R_Shoulder=[0, 0, -1.35]),
    "arm_down_L": smpl_pose(L_Shoulder=[0, 0, -1.5]),
    "walk": smpl_pose(L_Hip=[-0.45, 0, 0], R_Hip=[0.3, 0, 0], L_Knee=[0.4, 0, 0], R_Knee=[0.9, 0, 0], **ARMS_DOWN),
    "knee_bend": smpl_pose(L_Hip=[-0.9, 0, 0], L_Knee=[1.4, 0, 0], **ARMS_DOWN),
    "reach": smpl_pose(L_Shoulder=[0, -1.2, 0.3], L_Elbow=[0, -0.6, 0], Spine2=[0.2, 0.2, 0], R_Shoulder=[0, 0, 1.2]),
    "bend": smpl_pose(Spine1=[0.3, 0, 0], Spine2=[0.3, 0, 0], Spine3=[0.2, 0, 0], L_Shoulder=[0, -0.8, -1.1],
                      R_Shoulder=[0, 0.8, 1.1]),
    "twist": smpl_pose(Spine1=[0, 0.25, 0], Spine2=[0, 0.25, 0], Spine3=[0, 0.25, 0], **ARMS_DOWN),
}


@pytest.fixture(scope="module")
def model(body):
    return G.GarmentModel(body)


def instance(model, outfit, seed=0, **over):
    st = model.sample_style(np.random.default_rng([seed, outfit]), outfit)
    for k, v in over.items():
        setattr(st, k, v)
    return model.instance(st)


def rot(body, *names):
    return body.smpl_pose_to_rotmats(np.stack([POSES[n] for n in names]))


def normal_part(model, d):
    return np.einsum("...vi,vi->...v", d, model.geom.N_all)


# ------------------------------------------------------------------------------------ motions
def test_motion_library_deterministic_limits_smooth_30fps():
    a = M.motion_library("train", 3, 20, frames=40)
    b = M.motion_library("train", 3, 20, frames=40)
    c = M.motion_library("train", 4, 20, frames=40)
    assert M.FPS == 30
    assert [n for n, _ in a] == [n for n, _ in b]
    assert all(np.array_equal(p, q) for (_, p), (_, q) in zip(a, b))
    assert any(not np.allclose(p, q) for (_, p), (_, q) in zip(a, c))
    for name, p in a + M.motion_library("test", 3, 20, frames=40):
        assert p.shape == (40, 72) and np.isfinite(p).all()
        assert M.within_limits(p), name
        assert np.all(p[:, :3] == 0.0), "root rotation stays zero"
        R = axis_angle_to_matrix(p.reshape(40, 24, 3))
        cos = (np.einsum("tjab,tjab->tj", R[1:], R[:-1]) - 1) / 2
        step = np.arccos(np.clip(cos, -1, 1))
        assert step.max() < 0.5, f"{name}: {step.max():.2f} rad in one frame at 30 fps"
        acc = np.abs(np.diff(p, 2, axis=0))
        assert acc.max() < 0.35, f"{name}: jerky ({acc.max():.2f})"
    # every generator produces motion, and motions are rich (not one pose)
    assert all(np.ptp(p, axis=0).max() > 0.1 for _, p in a)


def test_train_and_test_motions_differ():
    train = M.sample_motions("train", 0, 64, 30)
    test = M.sample_motions("test", 0, 32, 30)
    gens_train = {m.generator for m in train}
    gens_test = {m.generator for m in test}
    assert gens_train.isdisjoint(M.TEST_ONLY) and set(M.TEST_ONLY) <= gens_test
    lo, hi = M.HELD_OUT
    for split, ms in (("train", train), ("test", test)):
        # every continuous parameter sits outside (train) / inside (test) the held-out band
        for m in ms:
            u = np.array(list(m.units.values()))
            assert len(u) >= 3, m.name
            inside = (u >= lo) & (u < hi)
            assert (inside if split == "test" else ~inside).all(), m.name
    P = np.stack([m.poses for m in train]).reshape(len(train), -1)
    Q = np.stack([m.poses for m in test]).reshape(len(test), -1)
    dist = np.sqrt(((Q[:, None] - P[None]) ** 2).mean(-1))
    assert dist.min() > 0.02, "a test motion repeats a training motion"


def test_pose_sign_conventions(body):
    """+x at a knee folds the shin backwards; +z at L_Shoulder raises the left arm."""
    def joints(**kw):
        return body.pose(body.smpl_pose_to_rotmats(smpl_pose(**kw)))[1][0]

    j = joints(L_Knee=[1.0, 0, 0])
    assert j[J["L_Ankle"], 1] > body.joints[J["L_Ankle"], 1] + 0.1  # body faces −Y: backwards is +Y
    j = joints(L_Shoulder=[0, 0, 0.8], R_Shoulder=[0, 0, -0.8])
    assert j[J["L_Wrist"], 2] > body.joints[J["L_Wrist"], 2] + 0.1
    assert j[J["R_Wrist"], 2] > body.joints[J["R_Wrist"], 2] + 0.1
    j = joints(L_Hip=[-0.8, 0, 0])
    assert j[J["L_Knee"], 1] < body.joints[J["L_Knee"], 1] - 0.1  # thigh forwards (−Y)
    # the library's standing pose has the arms lowered ~1.2 rad
    walk = M.make_motion("walk", np.random.default_rng(0), "train", 10).poses
    assert -1.45 < walk[0, 3 * J["L_Shoulder"] + 2] < -0.9 and 0.9 < walk[0, 3 * J["R_Shoulder"] + 2] < 1.45


# ------------------------------------------------------------------------------------ garments
def test_garment_determinism_and_seed_dependence(body):
    a = next(SyntheticSource(body, seed=5).sequences("train", 1, 8))
    b = next(SyntheticSource(body, seed=5).sequences("train", 1, 8))
    c = next(SyntheticSource(body, seed=6).sequences("train", 1, 8))
    assert a.disp.dtype == np.float32 and a.disp.shape == (8, body.n_vertices, 3)
    assert np.array_equal(a.disp, b.disp) and np.array_equal(a.pose, b.pose) and a.info == b.info
    assert not np.array_equal(a.disp, c.disp)
    np.testing.assert_allclose(a.rot, body.smpl_pose_to_rotmats(a.pose).astype(np.float32), atol=1e-6)


def test_displacements_are_a_function_of_the_pose_and_style(body, model):
    """No lag by default: a frame computed alone equals the same frame inside a sequence; only
    CAPE's 14 condition joints matter; the style's unit vector determines the garment."""
    src = SyntheticSource(body, seed=3)
    seq = next(src.sequences("train", 1, 12))
    inst = src.garment("train", 0)
    assert inst.style.swing == 0.0
    np.testing.assert_array_equal(inst.displacements(seq.rot[5:6].astype(np.float64))[0],
                                  inst.displacements(seq.rot.astype(np.float64))[5])
    np.testing.assert_allclose(seq.disp[5], inst.displacements(seq.rot[5:6].astype(np.float64))[0], atol=1e-6)
    # wrists, hands, ankles, feet and head are not conditions: they do not move the cloth
    R = rot(body, "walk", "reach")
    R2 = R.copy()
    for name in ("L_Wrist", "R_Hand", "L_Ankle", "R_Foot", "Head"):
        R2[:, J[name]] = axis_angle_to_matrix(np.array([0.3, -0.4, 0.5]))
    np.testing.assert_array_equal(inst.displacements(R), inst.displacements(R2))
    # nine unit style parameters; equal vectors, equal garments
    assert len(G.STYLE_DIMS) <= 10
    st = model.sample_style(np.random.default_rng(4), 2)
    v = st.vector()
    assert v.shape == (len(G.STYLE_DIMS),) and ((v >= 0) & (v <= 1)).all()
    st2 = G.GarmentStyle(outfit=2, long_sleeves=True, long_legs=False, **dict(zip(G.STYLE_DIMS, v)))
    np.testing.assert_array_equal(model.instance(st).displacements(R), model.instance(st2).displacements(R))


def test_outfit_coverage_regions(body, model):
    g = model.geom
    idx = g.idx
    L1, L2 = g.arm_len["L"]
    l1, l2 = g.leg_len["L"]
    forearm = np.zeros(body.n_vertices, bool)
    upper_forearm = np.zeros(body.n_vertices, bool)  # long sleeves slide down to mid-forearm with the arms up
    shin = np.zeros(body.n_vertices, bool)
    for s in "LR":
        forearm[idx[(g.a_arm[s] > 0.9) & (g.arm[s].s > L1 + 0.06) & (g.arm[s].s < L1 + L2 - 0.05)]] = True
        upper_forearm[idx[(g.a_arm[s] > 0.9) & (g.arm[s].s > L1 + 0.06) & (g.arm[s].s < L1 + L2 - 0.11)]] = True
        shin[idx[(g.a_leg[s] > 0.9) & (g.leg[s].s > l1 + 0.06) & (g.leg[s].s < l1 + l2 - 0.08)]] = True
    chest = np.zeros(body.n_vertices, bool)
    chest[idx[(g.arms < 0.1) & (np.abs(g.z - 1.15) < 0.05)]] = True
    thigh_top = np.zeros(body.n_vertices, bool)
    thigh_top[idx[(g.legs > 0.9) & (g.z > 0.75) & (g.z < 0.8)]] = True
    zero = g.hand | g.foot | g.head
    assert forearm.sum() > 50 and shin.sum() > 50 and chest.sum() > 30 and thigh_top.sum() > 20
    R = rot(body, "rest", "stand", "walk", "arms_up")
    for o, name in enumerate(OUTFITS):
        for seed in range(3):
            d = instance(model, o, seed).displacements(R)
            n = normal_part(model, d)
            assert np.all(d[:, zero] == 0.0), f"{name}: hands, feet or head carry cloth"
            assert (n[:, chest] >= G.CLEARANCE - 1e-6).all() and (n[:, thigh_top] >= G.CLEARANCE - 1e-6).all()
            if name.startswith("long"):
                assert (n[:3, forearm] >= G.CLEARANCE - 1e-6).all(), f"{name}: long sleeves cover the forearm"
                assert (n[:, upper_forearm] >= G.CLEARANCE - 1e-6).all(), f"{name}: long sleeves cover the forearm"
            else:
                assert np.all(d[:, forearm] == 0.0), f"{name}: short sleeves leave the forearm bare"
            if name.endswith("long"):
                assert (n[:, shin] >= G.CLEARANCE - 1e-6).all(), f"{name}: trousers cover the shin"
            else:
                assert np.all(d[:, shin] == 0.0), f"{name}: shorts leave the shin bare"


def test_never_inside_the_body_at_rest(body, model):
    sd = G.SurfaceDistance(body.vertices, body.faces)
    Ns = np.zeros((body.n_vertices, 3))
    Ns[model.geom.idx] = model.geom.Ns
    R = rot(body, "rest", "stand", "elbow_bent", "knee_bend", "bend", "arms_up", "twist")
    for o in range(4):
        for seed in range(2):
            d, cu, cl = instance(model, o, seed).displacements(R, return_coverage=True)
            gar = np.maximum(cu, cl) >= 0.5
            n = normal_part(model, d)
            assert n.min() >= -1e-9, "no vertex moves into the body along its normal"
            assert (n[gar] >= G.CLEARANCE - 1e-6).all(), "garment vertices keep the clearance"
            t = np.linalg.norm(d - n[..., None] * model.geom.N_all, axis=-1)
            assert t.max() <= G.TANGENT_MAX + 1e-6, "tangential part bounded"
            # and at most TANGENT_RATIO × the gap in the frame of the smoothed normals the cloth
            # is offset along (they differ from the true ones in creases)
            ns = np.einsum("bvi,vi->bv", d, Ns)
            ts = np.linalg.norm(d - ns[..., None] * Ns, axis=-1)
            assert (ts <= G.TANGENT_RATIO * ns + 1e-6).all(), "tangential part bounded"
            # the clothed rest surface is outside the body surface
            for k in range(len(R)):
                s = sd((body.vertices + d[k])[gar[k]])
                assert (s < 0.0).mean() < 0.002, f"outfit {o}: {np.mean(s < 0):.4f} of the garment inside"


def test_posed_clothed_vertices_stay_outside_the_posed_body(body, model):
    """Signed distance of posed garment vertices to the posed body (hands left out: a hand
    resting on a thigh is the motion's contact, not the garment's). LBS itself folds skin into
    skin at deep bends; we allow at most 1 % of garment vertices 1 mm or more inside."""
    names = ["stand", "walk", "arms_up", "elbow_bent", "knee_bend", "reach", "bend", "twist"]
    R = rot(body, *names)
    T = forward_kinematics(body.joints, body.parents, R)
    Vb = skin(body.vertices, body.weights, T)
    faces = body.faces[~model.geom.hand[body.faces].any(1)]
    sds = [G.SurfaceDistance(Vb[k], faces) for k in range(len(R))]
    for o in range(4):
        for seed in (1, 2):
            d, cu, cl = instance(model, o, seed).displacements(R, return_coverage=True)
            Vc = skin(body.vertices[None] + d.astype(np.float64), body.weights, T)
            for k, name in enumerate(names):
                gar = np.maximum(cu[k], cl[k]) >= 0.5
                s = sds[k](Vc[k][gar])
                frac = (s < -0.001).mean()
                assert frac <= 0.01, f"{OUTFITS[o]} {name}: {frac:.3%} inside the posed body"


def test_pose_dependence_elbow_fold_and_stretch(body, model):
    """A bent elbow: more cloth gap inside the bend (front of the elbow, where the forearm goes),
    less over the outside (stretched), and the displacement changes near the elbow only."""
    el = body.joints[J["L_Elbow"]]
    near = np.linalg.norm(body.vertices - el, axis=1) < 0.06
    front = near & (body.vertices[:, 1] < el[1] - 0.015)  # forearm flexes towards −Y (forwards)
    back = near & (body.vertices[:, 1] > el[1] + 0.015)
    far = np.linalg.norm(body.vertices - el, axis=1) > 0.3
    far &= np.abs(body.vertices[:, 0]) < 0.1  # torso centre
    R = rot(body, "rest", "elbow_bent")
    for seed in range(3):
        inst = instance(model, 2, seed, gravity=0.0)  # long sleeves, no gravity to isolate the bend
        d = inst.displacements(R)
        n = normal_part(model, d)
        assert np.abs(d[1, near] - d[0, near]).max() > 0.003, "bending the elbow changes the sleeve there"
        assert n[1, front].mean() > n[0, front].mean() + 0.001, "compression folds inside the bend"
        assert n[1, back].mean() < n[0, back].mean(), "stretch over the outside of the bend"
        assert np.abs(d[1, far] - d[0, far]).max() < 1e-6, "the elbow does not move the cloth on the belly"
    # loose sleeves fold by a centimetre or more (up to ~3) inside the bend, tight ones less
    rise = {}
    for lt in (0.1, 0.9):
        n = normal_part(model, instance(model, 2, 0, gravity=0.0, loose_top=lt).displacements(R))
        rise[lt] = (n[1, front] - n[0, front]).max()
    assert 0.01 < rise[0.9] < 0.04 and rise[0.1] < rise[0.9], rise


def test_pose_dependence_arms_up_lifts_the_shirt_hem(body, model):
    g = model.geom
    torso = (g.arms < 0.05) & (g.legs < 0.6)
    R = rot(body, "stand", "arms_up")
    belly = (g.arms < 0.05) & (g.legs < 0.05) & (np.abs(g.z - (g.z_hip + 0.15)) < 0.04)
    for seed in range(3):
        d, cu, _ = instance(model, 0, seed).displacements(R, return_coverage=True)
        cov = cu[:, g.idx][:, torso]
        z = g.z[torso]
        lowest = [z[c >= 0.5].min() for c in cov]
        assert lowest[1] > lowest[0] + 0.04, f"hem rides up several cm with the arms overhead: {lowest}"
        up = d[:, g.idx[belly], 2].astype(np.float64).mean(1)
        assert up[1] > up[0] + 0.01, f"the lower shirt slides up with its hem: {up}"


def test_pose_dependence_knee_bend_lifts_trouser_hem(body, model):
    g = model.geom
    R = rot(body, "stand", "knee_bend")
    leg = g.a_leg["L"] > 0.9
    for seed in range(3):
        _, _, cl = instance(model, 3, seed).displacements(R, return_coverage=True)
        s = g.leg["L"].s[leg]
        reach = [s[c[g.idx][leg] >= 0.5].max() for c in cl]
        assert reach[1] < reach[0] - 0.03, f"trouser hem lifts with the knee bent: {reach}"


def test_gravity_sag_follows_the_skinning_rotation(body, model):
    """The same garment with and without sag: the difference, posed by each vertex's blended
    skinning rotation, points down in the world for an arm held sideways and one hanging down,
    although in the rest frame the two differ (across the arm vs along it)."""
    g = model.geom
    sleeve = np.zeros(body.n_vertices, bool)
    L1, _ = g.arm_len["L"]
    sleeve[g.idx[(g.a_arm["L"] > 0.95) & (g.arm["L"].s > 0.06) & (g.arm["L"].s < L1 - 0.04)]] = True
    R = rot(body, "rest", "arm_down_L")
    T = forward_kinematics(body.joints, body.parents, R)
    A = np.einsum("vj,bjik->bvik", body.weights, T[..., :3, :3])  # blended rotations (B, V, 3, 3)
    for seed in range(3):
        with_sag = instance(model, 2, seed, gravity=1.0)
        no_sag = instance(model, 2, seed, gravity=0.0)
        delta = with_sag.displacements(R).astype(np.float64) - no_sag.displacements(R).astype(np.float64)
        posed = np.einsum("bvik,bvk->bvi", A, delta)
        down = -posed[..., 2]  # world −Z
        assert (down[:, sleeve].mean(1) > 0.0005).all(), "sag moves the cloth down in the world"
        rest_x = delta[:, sleeve, 0].mean(1)  # along the left arm (+X)
        rest_z = delta[:, sleeve, 2].mean(1)
        assert rest_z[0] < -0.0005 and abs(rest_x[0]) < abs(rest_z[0]), "arm sideways: sag across the arm (−Z)"
        assert rest_x[1] > 0.0005 and rest_x[1] > abs(rest_z[1]), "arm hanging: sag along the arm (+X, to the hand)"
    # a loose sleeve held sideways hangs centimetres below the arm and rests on top of it
    top = sleeve.copy()
    top[g.idx] &= g.arm["L"].rho[:, 2] > 0.8
    bottom = sleeve.copy()
    bottom[g.idx] &= g.arm["L"].rho[:, 2] < -0.8
    d = instance(model, 2, 0, loose_top=0.8).displacements(R[:1])
    n = normal_part(model, d)[0]
    assert n[bottom].mean() > n[top].mean() + 0.02, (n[bottom].mean(), n[top].mean())


def test_twist_turns_the_shirt_with_the_chest(body, model):
    """Twisting the torso, the lower shirt (posed) turns further than the skin under it."""
    g = model.geom
    lower = np.zeros(body.n_vertices, bool)
    lower[g.idx[(g.arms < 0.05) & (g.legs < 0.05) & (np.abs(g.z - (g.z_spine1 + 0.08)) < 0.05)]] = True
    R = rot(body, "twist")
    T = forward_kinematics(body.joints, body.parents, R)
    skin_p = skin(body.vertices, body.weights, T)[0]
    for seed in range(3):
        inst = instance(model, 0, seed)
        d = inst.displacements(R)
        cloth = skin(body.vertices[None] + d.astype(np.float64), body.weights, T)[0]
        def heading(P):  # angle about the vertical, 0 = straight ahead (−Y)
            return np.arctan2(P[..., 0], -(P[..., 1] - g.torso_y))

        turn = np.median(np.angle(np.exp(1j * (heading(cloth[lower]) - heading(skin_p[lower])))))
        chest = heading(T[0, J["Spine3"], :3, :3] @ np.array([0.0, -1.0, 0.0]) + np.array([0.0, g.torso_y, 0.0]))
        assert abs(chest) > 0.4 and np.sign(turn) == np.sign(chest) and abs(turn) > 0.05, (turn, chest)


def test_pose_dependence_and_compact_style(body, model):
    """The two design targets on small samples (``--stats`` measures them on the full sets):
    the rigid baseline of the evaluation (middle frame reused on the whole test sequence) is
    several mm per garment vertex, and an 18-component PCA of rest shapes reproduces held-out
    styles to well under a millimetre."""
    seq = np.zeros((5, 10, 3), np.float32)
    seq[:, :4] = 0.01
    seq[0, :4, 0] += 0.005  # one frame 5 mm off on 4 garment vertices
    r = rigid_baseline_error(seq)
    assert r["vertices"] == 4 and abs(r["rigid_m"] - 0.001) < 1e-6
    pd = pose_dependence(SyntheticSource(body, 0), 16)
    assert pd["rigid_m"] > 0.005, pd
    q = style_pca_residual(model, n_fit=30, n_test=8, seed=1)
    assert q["residual_m"] < 0.00085, q


# ------------------------------------------------------------------------------------ dataset
def test_packed_dataset_round_trip(tmp_path, body, root):
    out = str(tmp_path / "syn")
    frames = 9
    meta = build_dataset(out, os.path.join(root, "models", "bodies", "anny_default.npz"), seed=2, n_train=4,
                         n_test=4, frames_per_seq=frames, progress=None)
    kept = frames - 4
    for phase in ("train", "test"):
        p = read_dataset(out, phase)
        assert len(p) == 4 * kept
        assert p.disp.shape == (4 * kept, body.n_vertices, 3) and p.disp.dtype == np.float32
        assert p.pose.shape == (4 * kept, 72) and p.rot.shape == (4 * kept, 216)
        np.testing.assert_array_equal(p.clo_label.sum(0), [kept] * 4)  # balanced outfits
        assert (p.clo_label.sum(1) == 1).all()
        np.testing.assert_array_equal(p.seq, np.repeat(np.arange(4), kept))
        np.testing.assert_allclose(p.rot.reshape(-1, 24, 3, 3), body.smpl_pose_to_rotmats(p.pose), atol=1e-5)
        assert p.meta["phases"][phase]["frames"] == 4 * kept
        # the first and last 2 frames of each sequence are dropped
        motions = M.sample_motions(phase, 2, 4, frames)
        for k, m in enumerate(motions):
            np.testing.assert_array_equal(p.pose[k * kept:(k + 1) * kept], m.poses[2:-2].astype(np.float32))
    for key, val in (("source", "synthetic"), ("seed", 2), ("fps", 30), ("vertex_count", body.n_vertices),
                     ("topology_hash", body.topology_hash), ("outfits", list(OUTFITS)), ("body", "body.npz")):
        assert meta[key] == val, key
    assert meta["generator_version"] and meta["counts"]["train"]["frames"] == 4 * kept
    assert meta["dynamics"] is False and meta["style_dims"] == list(G.STYLE_DIMS)
    assert f"garments-{G.GARMENT_VERSION}" in meta["generator_version"]
    from cape_addon.core.body import Body

    b2 = Body.load(os.path.join(out, "body.npz"))
    assert b2.topology_hash == body.topology_hash and np.allclose(b2.vertices, body.vertices)
