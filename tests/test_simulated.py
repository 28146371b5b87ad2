"""The cloth-simulation data source (capenet.data.cloth, capenet.data.simulated): garments cut
from the body, the plan and its splits, the mapping back to the body, and a tiny `make simdata`
run end to end (Blender's cloth solver through bpy, in subprocesses)."""
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def base(body):
    from capenet.data.cloth import ClothBase

    return ClothBase(body)


def _style(outfit, seed=0):
    from capenet.data.cloth import sample_cloth_style

    return sample_cloth_style(np.random.default_rng([seed, outfit]), outfit)


def _reach(body, g, names):
    """How far down the limbs a garment reaches at rest: the largest distance of its source
    points from the limb's root joint along the named joints' chain."""
    J = {n: i for i, n in enumerate(body.joint_names)}
    src = np.einsum("vk,vkd->vd", g.src_weight, body.vertices[g.src_index])
    root = body.joints[J[names[0]]]
    end = body.joints[J[names[1]]]
    axis = (end - root) / np.linalg.norm(end - root)
    return float(((src - root) @ axis).max() / np.linalg.norm(end - root))


def test_garments_follow_the_outfit_and_are_clean_meshes(body, base):
    from capenet.data.cloth import PARTS

    for outfit, (long_sleeves, long_legs) in enumerate(((False, True), (False, False), (True, False), (True, True))):
        top, bottom = base.garments(_style(outfit))
        for g in (top, bottom):
            n = len(g.vertices)
            assert g.faces.min() == 0 and g.faces.max() == n - 1 and len(np.unique(g.faces)) == n
            assert np.allclose(g.weights.sum(1), 1) and (g.weights >= 0).all()
            assert 0 <= g.pin.min() and g.pin.max() == 1.0 and (g.pin > 0.99).sum() >= 10 and (g.pin > 0.3).sum() > 30  # a pinned band
            assert set(np.unique(g.part)) <= set(range(len(PARTS)))
            # every cloth vertex lies outside the skin it was cut from
            src = np.einsum("vk,vkd->vd", g.src_weight, body.vertices[g.src_index])
            nrm = np.einsum("vk,vkd->vd", g.src_weight, body.normals[g.src_index])
            assert (np.einsum("ij,ij->i", g.vertices - src, nrm) >= 0.0029).all()
        # sleeves past the elbow only for long sleeves, trouser legs past the knee only for long legs
        sleeve = _reach(body, top, ("L_Shoulder", "L_Elbow"))
        leg = _reach(body, bottom, ("L_Hip", "L_Knee"))
        assert (sleeve > 1.3) == long_sleeves, (outfit, sleeve)
        assert (leg > 1.3) == long_legs, (outfit, leg)
        assert sleeve > 0.2 and leg > 0.2  # short ones still have sleeves and legs
        # long sleeves and trousers have a pinned cuff
        cuff = (top.pin > 0.99) & (top.vertices[:, 0] > 0.5)
        assert cuff.any() == long_sleeves


def test_the_cut_follows_the_hem_line(body, base):
    """Boundary vertices of a garment sit on the coverage's 0.5 level (the hem), not on the coarse
    mesh's jagged edges (there they would lie anywhere between 0.5 and 1). Where the coverage
    ramp is narrower than a coarse edge (neckline, waistband: 1.5 cm) the cut, linear along
    the edge, misses the level by more, so the bound is on most of the boundary."""
    top, _ = base.garments(_style(3))
    cu, _ = base.coverage(_style(3))
    e = np.concatenate([top.faces[:, [0, 1]], top.faces[:, [1, 2]], top.faces[:, [2, 0]]])
    e = np.sort(e, 1)
    u, c = np.unique(e, axis=0, return_counts=True)
    boundary = np.unique(u[c == 1])
    level = np.einsum("vk,vk->v", top.src_weight, cu[top.src_index])
    assert len(boundary) > 50
    off = np.abs(level[boundary] - 0.5)
    assert np.median(off) < 0.08 and np.percentile(off, 90) < 0.3, (np.median(off), np.percentile(off, 90))


def test_plan_splits_motions_by_type_and_balances_outfits():
    from capenet.data import simulated as S

    plans = S.plan(0, {"train": (40, 10), "val": (8, 10), "test": (8, 12)})
    assert plans == S.plan(0, {"train": (40, 10), "val": (8, 10), "test": (8, 12)})  # deterministic
    by = {ph: [p for p in plans if p.phase == ph] for ph in ("train", "val", "test")}
    assert {p.generator for p in by["test"]} <= set(S.TEST_MOTIONS)
    assert not {p.generator for p in by["train"] + by["val"]} & set(S.TEST_MOTIONS)
    for ph, ps in by.items():
        for k in range(0, len(ps) - 3, 4):
            assert sorted(p.outfit for p in ps[k:k + 4]) == [0, 1, 2, 3], ph
    names = [p.name for p in plans]
    assert len(set(names)) == len(names)
    # a plan's key changes with what it simulates, so a resume re-simulates stale sequences
    p = by["train"][0]
    assert p.key() != S.Plan(p.phase, p.k, p.generator, p.frames + 1, p.outfit, p.seed).key()
    # validation motions are not training motions
    m_train = {p.k: p.motion().poses for p in by["train"][:8]}
    m_val = {p.k: p.motion().poses for p in by["val"]}
    assert all(not np.allclose(m_val[k], m_train[k]) for k in m_val if k in m_train)
    poses = S.full_poses(by["train"][0].motion().poses)
    assert len(poses) == S.SETTLE + S.TRANSITION + 10 and np.all(poses[:S.SETTLE] == 0)
    np.testing.assert_allclose(poses[S.SETTLE + S.TRANSITION - 1], poses[S.SETTLE + S.TRANSITION], atol=1e-9)


def test_speed_replays_play_their_sequences_motion_and_garment_at_another_speed(body, tmp_path, capsys):
    """Replay j plays sequence j's motion (same outfit, same style) at SPEEDS[j % 3]: its frame i
    is the motion at frame i·speed, root travel included; the sequences without replays keep
    the keys they had (so adding replays re-simulates nothing that exists)."""
    from capenet.data import simulated as S

    plans = S.plan(0, {"train": (6, 10, 3), "val": (2, 10)})
    assert plans == S.plan(0, S._counts_of(plans))
    own = [p for p in plans if p.base is None]
    assert own == S.plan(0, {"train": (6, 10), "val": (2, 10)})
    rep = [p for p in plans if p.base is not None]
    assert [(p.k, p.base, p.speed) for p in rep] == [(S.REPLAY_K0 + j, j, S.SPEEDS[j]) for j in range(3)]
    p0 = own[0]
    assert p0.key() == hashlib.sha256(json.dumps([S.SIM_VERSION, "train", 0, p0.generator, 10, p0.outfit, 0])
                                      .encode()).hexdigest()[:16]
    with pytest.raises(ValueError, match="replays"):
        S.plan(0, {"train": (2, 10, 3)})
    # on the command line: a usage error naming the count, and nothing simulated or packed
    out = tmp_path / "none"
    with pytest.raises(SystemExit) as e:
        S.main(["--out", str(out), "--sequences", "train=2,val=1,test=1", "--replays", "train=3"])
    assert e.value.code == 2 and "train: 3 speed replays of only 2 sequences" in capsys.readouterr().err
    assert not out.exists()
    for r in rep:
        b = own[r.base]
        assert (r.generator, r.outfit, r.style()) == (b.generator, b.outfit, b.style()) and r.key() != b.key()
        m = r.motion()
        assert len(m.poses) == int(np.ceil(9 * r.speed - 1e-9)) + 1
        trans = S.root_translation(body, r.generator, m.poses, m.params)
        poses, t = r.retime(m.poses, trans)
        assert poses.shape == (10, 72) and t.shape == (10, 3)
        whole = [i for i in range(10) if abs(i * r.speed - round(i * r.speed)) < 1e-9]
        R = lambda P: S.axis_angle_to_matrix(P.reshape(-1, 24, 3))  # noqa: E731
        np.testing.assert_allclose(R(poses[whole]), R(m.poses[[round(i * r.speed) for i in whole]]), atol=1e-9)
        np.testing.assert_allclose(t[whole], trans[[round(i * r.speed) for i in whole]], atol=1e-12)
    # every motion type (over time or spread over its clip): a double-speed replay's first half
    # is its sequence's motion twice as fast, a half-speed replay the first half of it slowed
    from capenet.data.motions import GENERATORS

    for gen in GENERATORS:
        phase = "test" if gen in S.TEST_MOTIONS else "train"
        seq = S.Plan(phase, 0, gen, 10, 0, 0).motion().poses
        for speed in (2.0, 0.5):
            r = S.Plan(phase, S.REPLAY_K0, gen, 10, 0, 0, speed, 0)
            mr = r.motion().poses
            got = R(r.retime(mr, np.zeros((len(mr), 3)))[0])
            i = np.arange(10)[(np.arange(10) * speed) % 1 == 0]
            i = i[i * speed <= 9]
            np.testing.assert_allclose(got[i], R(seq[(i * speed).astype(int)]), atol=1e-9, err_msg=f"{gen} x{speed}")
            assert np.abs(got - R(seq)).max() > 0.01, f"{gen} x{speed}: the replay is its sequence at the same speed"


def test_repeats_simulate_their_sequence_again_and_change_no_other_plan(capsys, tmp_path):
    """Repeat j (the fourth count) is sequence j again: its motion, outfit and style, at speed 1,
    as sequence REPEAT_K0 + j after the replays; adding repeats changes no other plan or key."""
    from capenet.data import simulated as S

    plans = S.plan(0, {"test": (3, 10, 1, 2)})
    assert plans == S.plan(0, S._counts_of(plans)) and S._counts_of(plans) == {"test": (3, 10, 1, 2)}
    assert plans[:4] == S.plan(0, {"test": (3, 10, 1)})
    rep = plans[4:]
    assert [(p.k, p.base, p.speed, p.repeat) for p in rep] == [(S.REPEAT_K0 + j, j, 1.0, True) for j in range(2)]
    for r in rep:
        b = plans[r.base]
        assert r.name == b.name.replace(f"test{b.k:04d}", f"test{r.k:04d}") + "_repeat" and r.key() != b.key()
        assert (r.generator, r.outfit, r.style()) == (b.generator, b.outfit, b.style())
        mr, mb = r.motion(), b.motion()
        np.testing.assert_array_equal(mr.poses, mb.poses)
        assert mr.params == mb.params
    with pytest.raises(ValueError, match="3 repeats of only 2"):
        S.plan(0, {"test": (2, 10, 0, 3)})
    out = tmp_path / "none"
    with pytest.raises(SystemExit) as e:
        S.main(["--out", str(out), "--sequences", "train=2,val=1,test=1", "--replays", "val=0,test=0", "--repeats", "test=2"])
    assert e.value.code == 2 and "test: 2 repeats of only 1 sequences" in capsys.readouterr().err
    assert not out.exists()


def test_holes_are_filled_only_where_the_garment_surrounds_them(body, base):
    """Skin poking through the cloth (a patch without cloth inside the rest coverage) gets the
    offsets around it; a bare patch open to uncovered skin (a hem that rode up) stays bare."""
    from capenet.data.simulated import BodyMapper

    m = BodyMapper.__new__(BodyMapper)
    import scipy.sparse as sp

    F = body.faces
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    n = body.n_vertices
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    m.adjacency = ((A + A.T) > 0).astype(float).tocsr()
    z = body.vertices[:, 2]
    expect = (z > 0.9) & (z < 1.3)  # a "garment" band at rest
    h = np.where(expect, 0.01, np.nan)
    hole = expect & (np.linalg.norm(body.vertices - body.vertices[np.argmin(np.abs(z - 1.1))], axis=1) < 0.04)
    h[hole] = np.nan
    hem = expect & (z < 0.93)  # the lower edge of the band, open to bare skin below
    h[hem] = np.nan
    out, filled = m.fill_holes(h, expect)
    assert filled == hole.sum() > 10
    np.testing.assert_allclose(out[hole], 0.01, atol=1e-6)
    assert np.isnan(out[hem]).all() and np.isnan(out[~expect]).all()


def test_quasi_static_measure_and_sequence_checks():
    from capenet.data.simulated import check_sequence, quasi_static

    rng = np.random.default_rng(0)
    T, V = 90, 50
    angle = np.sin(np.linspace(0, 6 * np.pi, T))  # the pose comes back again and again
    rot = np.tile(np.eye(3), (T, 24, 1, 1))
    rot[:, 1, 0, 0] = np.cos(angle)
    rot[:, 1, 0, 1] = -np.sin(angle)
    rot[:, 1, 1, 0] = np.sin(angle)
    rot[:, 1, 1, 1] = np.cos(angle)
    field = rng.normal(size=(V, 3))
    pose_only = 0.01 * angle[:, None, None] * field[None]
    q = quasi_static(pose_only, rot, tol=0.05)
    assert q["pairs"] > 10 and q["same_pose_m"] < 0.1 * q["rigid_m"]
    noisy = pose_only + 0.003 * rng.normal(size=pose_only.shape)
    assert quasi_static(noisy, rot, tol=0.05)["same_pose_m"] > 3 * q["same_pose_m"]
    ok = {"max_disp_m": 0.05, "hits_min": 900, "expected_covered": 1000, "holes_max": 20}
    assert check_sequence(ok) is None
    assert "exploded" in check_sequence(dict(ok, max_disp_m=0.4))
    assert "slipped off" in check_sequence(dict(ok, hits_min=100))
    assert "passed through the body" in check_sequence(dict(ok, holes_max=400))


def _run(args, timeout=900):
    p = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, PYTHONPATH=ROOT))
    assert p.returncode == 0, f"{args} exited {p.returncode}\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}"
    return p.stdout


def test_the_solver_run_maps_cloth_back_onto_the_body():
    """In bpy: pinned cloth follows Blender's armature exactly as core skinning poses the body,
    and every mapped vertex's clothed point lies on the simulated cloth or on its clearance."""
    out = _run([os.path.join(ROOT, "tests", "bl", "simulate.py")])
    assert "SIMULATE OK" in out


#: the tiny dataset of the end-to-end tests: 6 sequences (one a speed replay, one a repeat), 6 to 8 motion frames each
SIM_ARGS = ["--sequences", "train=2,val=1,test=1", "--frames", "train=6,val=6,test=8", "--replays", "train=1,val=0,test=0",
            "--repeats", "train=0,val=0,test=1"]
SIM_COUNTS = {"train": (2, 6, 1), "val": (1, 6), "test": (1, 8, 0, 1)}


@pytest.fixture(scope="module")
def simdata(tmp_path_factory):
    """One tiny `make simdata` run (2 workers) that the end-to-end tests start from, each on its
    own copy: (folder, log)."""
    out = tmp_path_factory.mktemp("simdata") / "sim"
    return out, _run(["-m", "capenet.data.simulated", "--out", str(out), *SIM_ARGS, "--jobs", "2"])


def _chunk_files(out, k, n):
    """The sequence files of chunk k of n (what `--chunk k/n` simulates)."""
    from capenet.data.simulated import plan, sequence_path

    return [sequence_path(str(out), p) for p in plan(0, SIM_COUNTS)[k - 1::n]]


def test_make_simdata_end_to_end_resumes_and_packs(simdata, tmp_path):
    import shutil

    from capenet.data.layout import read_dataset

    src, log = simdata
    assert "6 to go" in log and "6/6 sequences" in log and "eta" in log
    out = tmp_path / "sim"
    shutil.copytree(src, out)
    meta = json.load(open(out / "meta.json"))
    assert meta["source"] == "blender-cloth-simulation" and set(meta["phases"]) == {"train", "val", "test"}
    from capenet.data import simulated as S

    recorded = lambda m: 1 + S.TRANSITION + m - S.DROP  # noqa: E731  (the settled rest, the transition, the motion)
    for ph, frames in (("train", 3 * recorded(6)), ("val", recorded(6)), ("test", 2 * recorded(8))):
        d = read_dataset(str(out), ph)
        assert len(d.pose) == frames and d.disp.shape[1:] == (13718, 3), ph
        assert np.isfinite(d.disp).all() and np.abs(d.disp).max() < 0.15
        assert (np.linalg.norm(d.disp, axis=-1) > 0.001).mean() > 0.15  # garments are there
        # each sequence starts in the settled rest pose at the origin (what the window's hold pads with)
        first = np.flatnonzero(np.diff(np.concatenate([[-1], d.seq])) != 0)
        assert np.all(d.trans[first] == 0) and np.allclose(d.rot[first].reshape(-1, 24, 3, 3), np.eye(3), atol=1e-6)
    # the repeat: its sequence's motion and garment again, the cloth REPEAT_MASS heavier, packed
    # last and kept out of the dataset's statistics
    d = read_dataset(str(out), "test")
    info = meta["phases"]["test"]["info"]
    assert meta["phases"]["test"]["sequences"][1] == "test2000_" + meta["phases"]["test"]["sequences"][0][9:] + "_repeat"
    assert info[1]["repeat_of"] == meta["phases"]["test"]["sequences"][0] and info[1]["replay_of"] is None
    assert info[1]["style"] == info[0]["style"] and info[1]["motion_params"] == info[0]["motion_params"]
    assert info[1]["cloth"]["mass"] == info[0]["cloth"]["mass"] * (1 + S.REPEAT_MASS)
    a, b = (np.flatnonzero(np.asarray(d.seq) == j) for j in (0, 1))
    np.testing.assert_allclose(d.rot[a], d.rot[b], atol=1e-6)  # the same motion (to rounding: another process)
    np.testing.assert_allclose(d.trans[a], d.trans[b], atol=1e-9)
    assert np.abs(d.disp[a] - d.disp[b]).max() > 1e-4  # and another path of the solver
    assert meta["quasi_static"].get("test", {}).get("sequences", 0) <= 1
    assert (out / "body.npz").is_file() and "quasi_static" in meta
    assert 0 <= meta["jitter"]["train"]["despiked_fraction"] <= meta["jitter"]["train"]["raw_fraction"] <= 1
    assert "cleaning 6 sequence(s)" in log  # once each, cached for the statistics and the streaming
    assert 0 <= meta["medial"]["train"]["cut_offsets"] <= meta["medial"]["train"]["checked_offsets"]
    first = {f: (out / f).read_bytes() for f in os.listdir(out) if f.endswith(".npy")}
    args = ["-m", "capenet.data.simulated", "--out", str(out), *SIM_ARGS, "--jobs", "2"]
    # a rerun simulates nothing and packs the same dataset
    log = _run(args)
    assert "0 to go" in log and "cleaning" not in log
    assert all((out / f).read_bytes() == b for f, b in first.items())
    # lost sequences are re-simulated alone, each by the worker whose chunk it is in (the workers
    # run `--chunk k/2`, as a farm's tasks do, and simulate only their share)
    lost = [_chunk_files(out, k, 2)[0] for k in (1, 2)]
    for f in lost:
        os.remove(f)
    log = _run(args)
    assert "2 to go" in log and all(os.path.isfile(f) for f in lost)
    assert "cleaning 2 sequence(s)" in log  # the cache follows the sequence files
    assert log.count("frames simulated in") == 2, log
    for w, f in enumerate(lost):
        assert f"[w{w}] {os.path.splitext(os.path.basename(f))[0]}: " in log, log


def test_simulated_source_serves_the_data_source_interface(tmp_path, body):
    """SimulatedSource yields layout.Sequence objects like the procedural source: the pose (T, 72),
    rotations (T, 24, 3, 3) in the body frame, displacements (T, V, 3) and the outfit."""
    from capenet.data.simulated import SimulatedSource, sequence_path, plan
    from capenet.data.synthetic import DataSource

    src = SimulatedSource(body, str(tmp_path))
    assert isinstance(src, DataSource) and src.meta()["source"] == "blender-cloth-simulation"
    p = plan(0, {"val": (1, 6)})[0]
    # a stored sequence file is read back, not simulated again
    T, V = 2, body.n_vertices
    from cape_addon.core.npzio import save_npz

    os.makedirs(os.path.dirname(sequence_path(str(tmp_path), p)))
    pose = np.zeros((T, 72), np.float32)
    save_npz(sequence_path(str(tmp_path), p), {
        "pose": pose, "rot": body.smpl_pose_to_rotmats(pose).astype(np.float32), "disp": np.full((T, V, 3), 0.01, np.float32),
        "trans": np.zeros((T, 3), np.float32),
        "outfit": np.array([p.outfit], np.int32), "info": np.array([json.dumps({"plan_key": p.key(), "name": p.name})])})
    (seq,) = list(src.sequences("val", 1, 6))
    assert seq.name == p.name and seq.outfit == p.outfit and seq.disp.shape == (T, V, 3) and seq.rot.shape == (T, 24, 3, 3)
    np.testing.assert_array_equal(seq.rot, body.smpl_pose_to_rotmats(seq.pose))


def test_the_farm_templates_defaults_are_make_simdatas():
    """`make farm-simdata` (the template with its defaults) makes the dataset `make simdata` makes."""
    import yaml

    from capenet.data.simulated import DEFAULTS

    params = {p["name"]: p.get("default") for p in yaml.safe_load(open(os.path.join(ROOT, "farm", "simdata.yaml")))["parameterDefinitions"]}
    for name, slot in (("Sequences", 0), ("Frames", 1), ("Replays", 2), ("Repeats", 3)):
        got = dict(item.split("=") for item in params[name].split(","))
        assert got == {ph: str(c[slot] if len(c) > slot else 0) for ph, c in DEFAULTS.items()}, name


def test_the_farm_template_simulates_in_chunks_and_packs_the_same_dataset(simdata, tmp_path):
    """farm/simdata.yaml passes `openjd check`; `openjd run` runs the two chunks as separate
    Simulate tasks and packs them (all sequences but one of chunk 1 are already there, from the
    module's `make simdata` run, so only that one is simulated: the tasks resume like make
    simdata); packing
    the same chunk files elsewhere gives the same dataset."""
    import shutil

    src, _ = simdata

    openjd = os.path.join(os.path.dirname(sys.executable), "openjd")
    template = os.path.join(ROOT, "farm", "simdata.yaml")
    p = subprocess.run([openjd, "check", template], capture_output=True, text=True)
    assert p.returncode == 0 and "passes validation" in p.stdout, p.stdout + p.stderr
    out = tmp_path / "farm"
    for f in _chunk_files(src, 2, 2) + _chunk_files(src, 1, 2)[1:]:
        dst = out / os.path.relpath(f, src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
    params = ["-p", f"ProjectDir={ROOT}", "-p", f"OutDir={out}", "-p", f"Python={sys.executable}", "-p", "Chunks=2",
              "-p", "Sequences=train=2,val=1,test=1", "-p", "Frames=train=6,val=6,test=8", "-p", "Replays=train=1,val=0,test=0",
              "-p", "Repeats=train=0,val=0,test=1"]
    p = subprocess.run([openjd, "run", template, *params, "--step", "Pack", "--run-dependencies"], capture_output=True,
                       text=True, timeout=1200, env=dict(os.environ, PYTHONPATH=ROOT))
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-2000:]
    assert "Chunks run: 3" in p.stdout  # two Simulate tasks and the Pack
    assert p.stdout.count("frames simulated in") == 1, p.stdout[-4000:]  # chunk 1's missing sequence
    meta = json.load(open(out / "meta.json"))
    assert {ph: c["sequences"] for ph, c in meta["counts"].items()} == {"train": 3, "val": 1, "test": 2}
    other = tmp_path / "one_machine"
    shutil.copytree(out / "sequences", other / "sequences")
    _run(["-m", "capenet.data.simulated", "--out", str(other), "--pack", *SIM_ARGS])
    for f in sorted(os.listdir(out)):
        if f.endswith(".npy") or f == "meta.json":
            assert (out / f).read_bytes() == (other / f).read_bytes(), f


def test_root_translation_grounds_the_feet_travels_and_jumps(body):
    """The procedural motions gain a root translation: the lower ankle stays at its rest height
    (no sinking, no floating), walks travel forwards at their stride's speed, a jump flies a
    ballistic arc over its airborne frames."""
    from cape_addon.core.body import forward_kinematics
    from capenet.data import simulated as S

    plans = S.plan(0, {"train": (32, 40)})
    up = body.smpl_to_body @ np.array([0.0, 1.0, 0.0])
    fwd = body.smpl_to_body @ np.array([0.0, 0.0, 1.0])
    ank = [body.joint_names.index(n) for n in ("L_Ankle", "R_Ankle")]
    seen = set()
    for p in plans:
        if p.generator not in ("walk", "squat", "jump") or p.generator in seen:
            continue
        seen.add(p.generator)
        m = p.motion()
        t = S.root_translation(body, p.generator, m.poses, m.params)
        G = forward_kinematics(body.joints, body.parents, body.smpl_pose_to_rotmats(m.poses))[:, :, :3, 3] + t[:, None]
        low = (G[:, ank] @ up).min(1)
        rest = (body.joints[ank] @ up).min()
        if p.generator == "jump":
            assert (t @ up).max() > 0.1 and (low - rest).max() > 0.05  # off the ground
            assert np.abs(low - rest).min() < 1e-9  # and on it before and after
        else:
            np.testing.assert_allclose(low, rest, atol=1e-9)
        if p.generator == "walk":
            speed = (t[-1] - t[0]) @ fwd / ((len(t) - 1) / S.FPS)
            assert 0.4 < speed < 2.5, speed
        if p.generator == "squat":
            assert (t @ up).min() < -0.05  # the pelvis goes down with the knees
    assert seen == {"walk", "squat", "jump"}


def test_despike_removes_single_frame_jumps_and_keeps_steady_motion():
    from capenet.data.simulated import despike, jumps

    T, V = 12, 5
    ramp = np.linspace(0, 0.06, T)[:, None, None] * np.ones((1, V, 3))  # 5 mm per frame along each axis
    np.testing.assert_array_equal(despike(ramp), ramp)
    spiky = ramp.copy()
    spiky[5, 2] += 0.02  # one vertex jumps out for one frame and back
    out = despike(spiky)
    step = 0.06 / (T - 1)
    np.testing.assert_allclose(out, ramp, atol=step + 1e-12)  # the spike is gone; a neighbour's value at most
    assert np.abs(out - ramp).max() < 0.3 * 0.02
    assert jumps(spiky)[0] > jumps(out)[0] and jumps(out, 0.02)[0] == 0


def test_unfold_takes_the_cloth_into_a_crease_and_leaves_the_rest():
    """A 3 cm layer on an arm that comes down folds over in the armpit (the offset surface of a
    tight crease crosses itself): unfold lowers it there until it does not, and nowhere else."""
    from cape_addon.core.geometry import VertexNormals
    from cape_addon.core.rotations import axis_angle_to_matrix
    from capenet.data.simulated import CLEARANCE, folded_faces, unfold
    from cape_addon.core.body import Body

    body = Body.load(os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
    J = {n: i for i, n in enumerate(body.joint_names)}
    aa = np.zeros((2, 24, 3))
    aa[0, J["R_Shoulder"], 1] = -1.0  # frame 0: the right arm down against the side
    rot = axis_angle_to_matrix(aa)  # frame 1: the rest pose, arms out
    V = body.vertices
    N = VertexNormals(body.faces, body.n_vertices)(V)
    upper = (V[:, 2] > 1.0) & (V[:, 2] < 1.4) & (np.abs(V[:, 0]) < 0.33)  # torso and upper arms
    disp = np.where(upper[None, :, None], 0.03 * N[None], 0.0).repeat(2, 0)
    flip, counted = folded_faces(body, disp, rot)
    assert flip[0].sum() > 20 and flip[1].sum() == 0  # the crease folds, the open armpit does not
    out, stats = unfold(body, disp, rot)
    assert stats["folded"] == flip.sum() and stats["counted"] == counted.sum()
    after, _ = folded_faces(body, out, rot)
    assert after.sum() == stats["left"] <= flip.sum() // 10
    h0, h = np.linalg.norm(disp, axis=-1), np.linalg.norm(out, axis=-1)
    np.testing.assert_array_equal(out[1], disp[1])  # a frame without folds is untouched
    lowered = h < h0 - 1e-12
    assert lowered[0].any() and not (h > h0 + 1e-12).any()  # offsets only go down
    assert h[upper[None] & (h0 > 0)].min() >= CLEARANCE - 1e-12  # never under the clearance
    on_folds = np.zeros(body.n_vertices, bool)
    on_folds[body.faces[flip[0]]] = True
    near = np.zeros(body.n_vertices, bool)
    near[body.faces[on_folds[body.faces].any(1)]] = True  # their faces' vertices (lowering may fold those)
    assert not lowered[0][~near].any()  # only where the surface folded ...
    assert lowered[0].sum() < 0.05 * upper.sum()  # ... a small patch of the layer
    assert (V[lowered[0], 0] < 0).all()  # the right side (the arm that came down)
    cos = (out[0][lowered[0]] * disp[0][lowered[0]]).sum(-1) / (h[0][lowered[0]] * h0[0][lowered[0]])
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)  # each offset keeps its direction


def test_clip_medial_cuts_the_ray_that_left_a_closed_armpit_and_keeps_open_cloth():
    """An 8 cm offset out of a closed armpit ends past the middle of the gap between arm and
    torso (the mapping's ray met the sleeve beyond the arm): clip_medial cuts it below 4 cm, keeps
    its direction, and leaves the same offset on the open belly and on the open armpit alone."""
    from cape_addon.core.body import Body
    from cape_addon.core.geometry import VertexNormals
    from cape_addon.core.rotations import axis_angle_to_matrix
    from capenet.data.simulated import CLEARANCE, MEDIAL_MIN, clip_medial

    body = Body.load(os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
    J = {n: i for i, n in enumerate(body.joint_names)}
    aa = np.zeros((2, 24, 3))
    aa[0, J["R_Shoulder"], 1] = -1.2  # frame 0: the right arm down, the armpit closed
    rot = axis_angle_to_matrix(aa)  # frame 1: the rest pose, arms out
    V = body.vertices
    N = VertexNormals(body.faces, body.n_vertices)(V)
    armpit = np.linalg.norm(V - [-0.173, -0.049, 1.234], axis=1) < 0.02
    belly = np.linalg.norm(V - [0.0, -0.12, 1.05], axis=1) < 0.03
    belly &= N[:, 1] < -0.8  # the front of the belly, facing forward
    small = np.linalg.norm(V - [0.0, 0.05, 1.06], axis=1) < 0.03  # the back, under MEDIAL_MIN
    assert armpit.sum() >= 3 and belly.sum() >= 3 and small.sum() >= 3
    disp = np.zeros((2, body.n_vertices, 3))
    disp[:, armpit | belly] = 0.08 * N[armpit | belly]
    disp[:, small] = 0.5 * MEDIAL_MIN * N[small]
    out, stats = clip_medial(body, disp, rot)
    h0, h = np.linalg.norm(disp, axis=-1), np.linalg.norm(out, axis=-1)
    assert h[0, armpit].max() < 0.04  # the fin cut ...
    assert h[0, armpit].min() >= CLEARANCE - 1e-12  # ... never under the clearance
    np.testing.assert_array_equal(out[0, belly], disp[0, belly])  # open cloth kept
    np.testing.assert_array_equal(out[0, small], disp[0, small])  # short offsets not checked
    np.testing.assert_array_equal(out[1], disp[1])  # the open armpit keeps its 8 cm
    cut = h < h0 - 1e-12
    assert stats["cut"] == cut.sum() and stats["checked"] == 2 * (armpit | belly).sum()
    assert not (h > h0 + 1e-12).any()
    cos = (out[cut] * disp[cut]).sum(-1) / (h[cut] * h0[cut])
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)  # directions kept
