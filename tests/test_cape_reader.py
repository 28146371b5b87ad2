"""The CAPE dataset reader, on synthetic data written in CAPE's layouts (no CAPE or SMPL data)."""
import json
import os
import pickle
import subprocess
import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cape_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, Body, topology_hash
from capenet.data.cape.cli import main as cli_main
from capenet.data.cape.common import CapeDataError
from capenet.data.cape.convert import convert, detect_layout
from capenet.data.cape.meshes import load_faces, read_mesh
from capenet.data.cape.packed import pseudo_sequence_ids
from capenet.data.cape.protocol import load_subject_genders
from capenet.data.cape.release import outfit_of, parse_outfit_map
from capenet.data.cape.smpl import load_smpl_model
from capenet.data.cape.split import plan_raw, split_sequences
from capenet.data.layout import OUTFITS, Sequence, read_dataset, recorded_clothing, write_dataset
from tests import fixtures_cape as fx

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    """A raw release, a fake SMPL model and an OBJ with the faces (all synthetic)."""
    root = tmp_path_factory.mktemp("cape_raw")
    data = root / "release"
    truth = fx.write_raw_release(str(data))
    model = fx.fake_smpl_model(truth["verts"], truth["faces"])
    np.savez(root / "SMPL_FAKE.npz", **model)
    fx.write_obj(str(root / "template.obj"), truth["verts"], truth["faces"])
    return {"root": root, "data": str(data), "truth": truth, "model": str(root / "SMPL_FAKE.npz"),
            "model_dict": model, "faces": str(root / "template.obj")}


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("cape_out") / "data"
    meta = convert(raw["data"], str(out), faces=raw["faces"], smpl_model=raw["model"],
                      test_sequences=["00096/longlong_hips", "tilt_twist_left"])
    return str(out), meta


def _copy_release(raw, tmp_path):
    import shutil

    dst = tmp_path / "release"
    shutil.copytree(raw["data"], dst)
    return dst


def _cli(args, capsys):
    rc = cli_main([str(a) for a in args] + ["--quiet"])
    err = capsys.readouterr().err.strip()
    return rc, err


# ----------------------------------------------------------------------------- conversion
def test_raw_conversion_values(raw, converted):
    out, meta = converted
    truth = raw["truth"]
    V = len(truth["verts"])
    assert meta["source"] == "cape" and meta["vertex_count"] == V and meta["outfits"] == list(OUTFITS)
    assert meta["fps"] == 60.0 and meta["subjects"] == ["00032", "00096"]
    assert sorted(meta["sequences"]) == sorted(truth["seqs"])
    for phase in ("train", "test"):
        d = read_dataset(out, phase)
        names = meta["phases"][phase]["sequences"]
        assert d.disp.shape == (len(d), V, 3) and d.rot.shape == (len(d), 216)
        assert d.disp.dtype == np.float32 and d.seq.dtype == np.int32
        for k, name in enumerate(names):
            t = truth["seqs"][name]
            rows = np.flatnonzero(d.seq == k)
            assert len(rows) == len(t["frames"]) - 4  # first and last 2 frames dropped
            assert np.array_equal(rows, np.arange(rows[0], rows[0] + len(rows)))
            keep = slice(2, -2)
            minimal = truth["minimal"][t["subject"]]
            np.testing.assert_allclose(d.disp[rows], t["v_cano"][keep] - minimal, atol=1e-6)
            np.testing.assert_allclose(d.pose[rows], t["pose"][keep], atol=1e-6)
            ref_rot = Rotation.from_rotvec(t["pose"][keep].reshape(-1, 3)).as_matrix().reshape(-1, 216)
            np.testing.assert_allclose(d.rot[rows], ref_rot, atol=1e-6)  # row-major 3×3 per joint
            onehot = np.zeros(4)
            onehot[OUTFITS.index(name.split("/")[1].split("_")[0])] = 1
            assert (d.clo_label[rows] == onehot).all()
            info = meta["phases"][phase]["info"][k]
            assert info["first_frame"] == t["frames"][2] and info["last_frame"] == t["frames"][-3]
            assert info["subject"] == t["subject"]
    mins = np.load(os.path.join(out, "minimal_bodies.npz"))
    np.testing.assert_allclose(mins["00096"], truth["minimal"]["00096"], atol=1e-6)


def test_split_is_by_sequence(raw, converted):
    out, meta = converted
    tr, te = meta["phases"]["train"]["sequences"], meta["phases"]["test"]["sequences"]
    assert set(te) == {"00096/longlong_hips", "00032/shortlong_tilt_twist_left"}
    assert not set(tr) & set(te) and sorted(tr + te) == sorted(raw["truth"]["seqs"])
    names = sorted(raw["truth"]["seqs"])
    # seeded split: deterministic, disjoint, independent of listing order
    a = split_sequences(names, test_fraction=0.4, seed=3)
    b = split_sequences(names[::-1], test_fraction=0.4, seed=3)
    assert set(a[1]) == set(b[1]) and len(a[1]) == 2 and not set(a[0]) & set(a[1])
    assert sorted(a[0] + a[1]) == names
    seeds = {tuple(sorted(split_sequences(names, test_fraction=0.4, seed=s)[1])) for s in range(8)}
    assert len(seeds) > 1
    tr2, te2, _ = split_sequences(names, test_subjects=["00096"])
    assert set(te2) == {n for n in names if n.startswith("00096/")}
    tr3, te3, _ = split_sequences(names, test_sequences=["*hips"])
    assert set(te3) == {"00032/shortshort_hips", "00096/longlong_hips"}
    with pytest.raises(CapeDataError, match="matches no sequence"):
        split_sequences(names, test_sequences=["nosuchmotion"])
    with pytest.raises(CapeDataError, match="no training sequence"):
        split_sequences(names, test_subjects=["00032", "00096"])


def test_seeded_split_conversion(raw, tmp_path):
    meta = convert(raw["data"], str(tmp_path / "o"), faces=raw["faces"], smpl_model=raw["model"],
                      split="random", test_fraction=0.3, seed=5, subjects=["00032"])
    tr, te = meta["phases"]["train"]["sequences"], meta["phases"]["test"]["sequences"]
    assert len(te) == 1 and len(tr) == 2 and all(n.startswith("00032/") for n in tr + te)
    assert meta["split"] == {"method": "seeded", "seed": 5, "test_fraction": 0.3, "gender": "all"}


def test_body_asset(raw, converted):
    out, meta = converted
    truth = raw["truth"]
    body = Body.load(os.path.join(out, meta["body"]))
    assert body.topology_hash == meta["topology_hash"] == topology_hash(truth["faces"])
    assert np.array_equal(body.faces, truth["faces"])
    mean_min = np.mean([truth["minimal"][s] for s in ("00032", "00096")], 0)
    np.testing.assert_allclose(body.vertices, mean_min, atol=1e-6)
    np.testing.assert_allclose(body.joints, raw["model_dict"]["J_regressor"] @ mean_min, atol=1e-5)
    np.testing.assert_allclose(body.weights, raw["model_dict"]["weights"], atol=1e-6)
    assert body.joint_names == SMPL_JOINT_NAMES and tuple(body.parents) == SMPL_PARENTS
    assert np.allclose(body.smpl_to_body, np.eye(3))
    # rot in the body frame is what the body's own conversion gives
    d = read_dataset(out, "train")
    np.testing.assert_allclose(body.smpl_pose_to_rotmats(d.pose[:3]).reshape(3, 216), d.rot[:3], atol=1e-6)


def test_streamed_and_in_memory_sequences_write_the_same_files(tmp_path):
    from capenet.data.layout import source_from_sequence

    rng = np.random.default_rng(0)
    V = 7
    seqs = []
    for k, T in enumerate((3, 5)):
        pose = rng.normal(size=(T, 72))
        seqs.append(Sequence(f"s{k}", pose, fx.rodrigues_flat(pose).reshape(T, 24, 3, 3), rng.normal(size=(T, V, 3)), k + 1,
                             {"motion": f"m{k}"}))
    phases = {"train": seqs, "test": seqs[:1]}
    m1 = write_dataset(str(tmp_path / "a"), phases, {"source": "x"})
    m2 = write_dataset(str(tmp_path / "b"), {p: [source_from_sequence(s) for s in v] for p, v in phases.items()},
                       {"source": "x"}, V)
    assert m1 == m2
    for name in sorted(os.listdir(tmp_path / "a")):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_reuse_and_atomic_output(raw, tmp_path, capsys):
    out = tmp_path / "o"
    base = ["--data", raw["data"], "--out", out, "--faces", raw["faces"], "--smpl-model", raw["model"]]
    args = base + ["--split", "random", "--gender", "all"]
    assert _cli(args, capsys)[0] == 0
    stamp = os.stat(out / "train_disp.npy").st_mtime_ns
    assert _cli(args, capsys)[0] == 0  # unchanged inputs: skipped
    assert os.stat(out / "train_disp.npy").st_mtime_ns == stamp
    meta_before = (out / "meta.json").read_text()
    # a failing conversion leaves the previous dataset as it was, and no partial folder
    rc, err = _cli(base + ["--subjects", "00032", "--test-sequences", "nosuch"], capsys)
    assert rc == 2 and "nosuch" in err
    data2 = _copy_release(raw, tmp_path)
    bad = sorted((data2 / "sequences" / "00096" / "longlong_hips").iterdir())[5]
    with np.load(bad) as z:
        d = dict(z)
    d["v_cano"][3, 1] = np.nan
    np.savez(bad, **d)
    rc, err = _cli(["--data", data2] + args[2:], capsys)
    assert rc == 2 and str(bad) in err
    assert (out / "meta.json").read_text() == meta_before
    assert not (out / ".cape_reader.partial").exists()


# ----------------------------------------------------------------------------- bad inputs
def test_missing_folders(raw, tmp_path, capsys):
    rc, err = _cli(["--data", tmp_path / "nope", "--out", tmp_path / "o", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "no such folder" in err and "\n" not in err
    (tmp_path / "empty").mkdir()
    with pytest.raises(CapeDataError, match="missing folder sequences/"):
        convert(str(tmp_path / "empty"), str(tmp_path / "o"), layout="raw", smpl_model=raw["model"])
    rc, err = _cli(["--data", tmp_path / "empty", "--out", tmp_path / "o", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "no CAPE data" in err
    (tmp_path / "empty" / "sequences" / "00032" / "longlong_x").mkdir(parents=True)
    rc, err = _cli(["--data", tmp_path / "empty", "--out", tmp_path / "o", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "no sequences found" in err
    data = _copy_release(raw, tmp_path)
    os.remove(data / "minimal_body_shape" / "00096" / "00096_minimal.npy")
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", raw["model"], "--faces", raw["faces"],
                    "--split", "random", "--gender", "all"], capsys)
    assert rc == 2 and "00096_minimal.npy" in err and "missing minimal body" in err
    rc, err = _cli(["--data", raw["data"], "--out", tmp_path / "o", "--smpl-model", raw["model"], "--subjects", "99999"], capsys)
    assert rc == 2 and "99999" in err
    rc, err = _cli(["--data", raw["data"], "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "SMPL model is required" in err


def test_vertex_count_mismatch(raw, tmp_path, capsys):
    data = _copy_release(raw, tmp_path)
    f = sorted((data / "sequences" / "00032" / "shortshort_hips").iterdir())[4]
    with np.load(f) as z:
        d = dict(z)
    d["v_cano"] = d["v_cano"][:-1]
    np.savez(f, **d)
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", raw["model"], "--faces", raw["faces"]], capsys)
    assert rc == 2 and str(f) in err and "vertex count mismatch" in err
    # a faces mesh or SMPL model of another vertex count
    small_v, small_f = fx.capsule(6, 8)
    fx.write_obj(str(tmp_path / "small.obj"), small_v, small_f)
    rc, err = _cli(["--data", raw["data"], "--out", tmp_path / "o", "--smpl-model", raw["model"], "--faces", tmp_path / "small.obj"], capsys)
    assert rc == 2 and "small.obj" in err and "vertex count mismatch" in err
    np.savez(tmp_path / "small_model.npz", **fx.fake_smpl_model(small_v, small_f))
    rc, err = _cli(["--data", raw["data"], "--out", tmp_path / "o", "--smpl-model", tmp_path / "small_model.npz"], capsys)
    assert rc == 2 and "small_model.npz" in err and "vertex count mismatch" in err


def test_nan_and_missing_key(raw, tmp_path, capsys):
    data = _copy_release(raw, tmp_path)
    f = sorted((data / "sequences" / "00096" / "longshort_ballerina_spin").iterdir())[3]
    with np.load(f) as z:
        d = dict(z)
    d["pose"][5] = np.inf
    np.savez(f, **d)
    opts = ["--split", "random", "--gender", "all"]
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", raw["model"]] + opts, capsys)
    assert rc == 2 and str(f) in err and "pose contains NaN or infinity" in err
    d["pose"][5] = 0.0
    del d["v_cano"]
    np.savez(f, **d)
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", raw["model"]] + opts, capsys)
    assert rc == 2 and str(f) in err and "missing key v_cano" in err
    m = data / "minimal_body_shape" / "00032" / "00032_minimal.npy"
    a = np.load(m)
    a[0, 0] = np.nan
    np.save(m, a)
    with pytest.raises(CapeDataError, match="00032_minimal.npy contains NaN"):
        convert(str(data), str(tmp_path / "o"), smpl_model=raw["model"])


def test_unknown_outfit_and_mapping(raw, tmp_path, capsys):
    data = _copy_release(raw, tmp_path)
    src = data / "sequences" / "00032" / "shortshort_hips"
    dst = data / "sequences" / "00032" / "blazerlong_volleyball"
    os.rename(src, dst)
    rc, _ = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", raw["model"]], capsys)
    assert rc == 0  # other outfits are left out by default (test_extra_outfit_folders_are_skipped)
    meta = convert(str(data), str(tmp_path / "o"), smpl_model=raw["model"], outfit_map="blazerlong=longlong",
                      test_sequences=["hips"])
    k = meta["phases"]["train"]["sequences"].index("00032/blazerlong_volleyball")
    d = read_dataset(str(tmp_path / "o"), "train")
    assert (d.clo_label[d.seq == k] == [0, 0, 0, 1]).all()
    assert meta["phases"]["train"]["info"][k]["outfit_folder"] == "blazerlong"
    meta = convert(str(data), str(tmp_path / "o2"), smpl_model=raw["model"], outfit_map={"blazerlong": "skip"})
    assert "00032/blazerlong_volleyball" not in meta["sequences"]
    assert {"sequence": "00032/blazerlong_volleyball", "reason": "outfit blazerlong mapped to skip"} in meta["skipped"]
    with pytest.raises(CapeDataError, match="not one of"):
        parse_outfit_map("blazerlong=tuxedo")
    with pytest.raises(CapeDataError, match="cannot read the outfit"):
        outfit_of("squat")


# ----------------------------------------------------------------------------- files of the user
def test_mesh_readers(tmp_path):
    V, F = fx.capsule(5, 7)
    fx.write_obj(str(tmp_path / "t.obj"), V, F)
    fx.write_obj(str(tmp_path / "q.obj"), V, F, quads=True)
    fx.write_ply(str(tmp_path / "b.ply"), V, F, binary=True)
    fx.write_ply(str(tmp_path / "a.ply"), V, F, binary=False)
    np.save(tmp_path / "f.npy", F.astype(np.int32))
    for name in ("t.obj", "q.obj", "b.ply", "a.ply"):
        v, f = read_mesh(str(tmp_path / name))
        np.testing.assert_allclose(v, V, atol=1e-6)
        assert np.array_equal(f, F), name
    assert np.array_equal(load_faces(str(tmp_path / "f.npy"), len(V)), F)
    assert (tmp_path / "q.obj").read_text().count("\nf ") < len(F)  # really had quads
    np.save(tmp_path / "bad.npy", F + 1)
    with pytest.raises(CapeDataError, match="outside the"):
        load_faces(str(tmp_path / "bad.npy"), int(F.max()) + 1)


def _polygon_ply(path, verts, polygons, binary):
    """A big-endian binary or ascii PLY with double vertices and a scalar before each face's list."""
    import struct

    head = ["ply", "format " + ("binary_big_endian 1.0" if binary else "ascii 1.0"), f"element vertex {len(verts)}",
            "property double x", "property double y", "property double z", f"element face {len(polygons)}",
            "property uchar flag", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        for v in verts:
            fh.write(struct.pack(">ddd", *v) if binary else (" ".join(map(str, v)) + "\n").encode())
        for p in polygons:
            fh.write(struct.pack(">BB" + "i" * len(p), 7, len(p), *p) if binary
                     else (f"7 {len(p)} " + " ".join(map(str, p)) + "\n").encode())


def test_polygons_are_fans_in_file_order(tmp_path):
    """Polygons of any size, mixed, become fans (0, k, k+1) in file order, every vertex kept in
    file order (what trimesh does not do: it reorders mixed polygons and rotates quads); a
    malformed OBJ line is named by file and line."""
    verts = np.arange(18.0).reshape(6, 3)
    polygons = [(0, 1, 2, 3), (1, 2, 4), (0, 1, 2, 3, 4), (4, 3, 2)]  # vertex 5 on no face
    fans = [[0, 1, 2], [0, 2, 3], [1, 2, 4], [0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]]
    for binary in (True, False):
        _polygon_ply(str(tmp_path / "p.ply"), verts, polygons, binary)
        v, f = read_mesh(str(tmp_path / "p.ply"))
        assert v.dtype == np.float64 and f.dtype == np.int64 and f.tolist() == fans, binary
        np.testing.assert_array_equal(v, verts)
    lines = [f"v {x} {y} {z}" for x, y, z in verts[:4]] + ["vt 0 0", "usemtl a", "f 1/1 2/1 3/1 4/1", "o b"]
    lines += [f"v {x} {y} {z}" for x, y, z in verts[4:]] + ["usemtl b", "f 2 3 -2", "f 1//1 2//1 3//1 4//1 5//1", "f -2 -3 -4"]
    (tmp_path / "p.obj").write_text("\n".join(lines) + "\n")
    v, f = read_mesh(str(tmp_path / "p.obj"))
    np.testing.assert_array_equal(v, verts)
    assert f.tolist() == fans
    for text, line, what in (("v 0 0 0\nv 0 0\n", 2, "vertex line with fewer than 3 coordinates"),
                             ("v 0 0 0\nf 1 x 1\n", 2, "unreadable face line"),
                             ("v 0 0 0\n\nf 1 1\n", 3, "face with fewer than 3 vertices")):
        (tmp_path / "bad.obj").write_text(text)
        with pytest.raises(CapeDataError, match=f"bad.obj:{line}: {what}"):
            read_mesh(str(tmp_path / "bad.obj"))


def test_packed_conversion_is_reused_until_an_input_changes(raw, packed, tmp_path):
    data, _ = packed
    out = str(tmp_path / "o")
    lines = []
    first = convert(data, out, smpl_model=raw["model"], faces=raw["faces"])
    again = convert(data, out, smpl_model=raw["model"], faces=raw["faces"], log=lines.append)
    assert again == first and lines == [f"{out} is up to date (36 train, 19 test frames)"]
    lines.clear()
    other = convert(data, out, smpl_model=raw["model"], faces=raw["faces"], pose_jump=0.4, log=lines.append)
    assert other["pose_jump"] == 0.4 and not any("up to date" in ln for ln in lines)
    assert other["conversion"]["fingerprint"] != first["conversion"]["fingerprint"]
    lines.clear()
    convert(data, out, smpl_model=raw["model"], faces=raw["faces"], pose_jump=0.4, reuse=False, log=lines.append)
    assert not any("up to date" in ln for ln in lines)


def test_smpl_model_npz_and_errors(raw, tmp_path):
    m = load_smpl_model(raw["model"])
    assert tuple(m.parents) == SMPL_PARENTS and m.weights.shape == (len(raw["truth"]["verts"]), 24)
    d = dict(raw["model_dict"])
    del d["J_regressor"]
    np.savez(tmp_path / "m.npz", **d)
    with pytest.raises(CapeDataError, match="missing key J_regressor"):
        load_smpl_model(str(tmp_path / "m.npz"))
    d = dict(raw["model_dict"], weights=np.ones((len(raw["truth"]["verts"]), 52)) / 52)
    np.savez(tmp_path / "m.npz", **d)
    with pytest.raises(CapeDataError, match="24-joint SMPL"):
        load_smpl_model(str(tmp_path / "m.npz"))


def _fake_chumpy():
    """A stand-in ``chumpy.ch.Ch`` that pickles as chumpy does (state dict with ``x``)."""
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x, np.float64)
            self._dirty_vars = set()

        def __getstate__(self):
            return dict(self.__dict__)

    class Select(Ch):  # a chumpy expression: no plain x
        def __init__(self):
            self.a = 1

    Ch.__module__ = Select.__module__ = "chumpy.ch"
    Ch.__qualname__, Select.__qualname__ = "Ch", "Select"
    ch.Ch, ch.Select = Ch, Select
    return ch


def test_smpl_model_pickle_without_chumpy(raw, tmp_path):
    import scipy.sparse as sp

    ch = _fake_chumpy()
    root = types.ModuleType("chumpy")
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = root, ch
    try:
        d = dict(raw["model_dict"])
        model = {"v_template": ch.Ch(d["v_template"]), "weights": ch.Ch(d["weights"]),
                 "J_regressor": sp.csc_matrix(d["J_regressor"]), "kintree_table": d["kintree_table"], "f": d["f"],
                 "bs_style": "lbs"}
        with open(tmp_path / "m.pkl", "wb") as fh:
            pickle.dump(model, fh, protocol=2)
        model["v_template"] = ch.Select()
        with open(tmp_path / "expr.pkl", "wb") as fh:
            pickle.dump(model, fh, protocol=2)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    m = load_smpl_model(str(tmp_path / "m.pkl"))
    np.testing.assert_allclose(m.J_regressor, d["J_regressor"])
    np.testing.assert_allclose(m.v_template, d["v_template"])
    with pytest.raises(CapeDataError, match="needs chumpy"):
        load_smpl_model(str(tmp_path / "expr.pkl"))


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickle_with_foreign_objects_is_refused(tmp_path):
    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump({"weights": _Evil()}, fh)
    with pytest.raises(CapeDataError, match="does not hold; not loading it"):
        load_smpl_model(str(tmp_path / "evil.pkl"))


# ----------------------------------------------------------------------------- packed input
@pytest.fixture(scope="module")
def packed(tmp_path_factory, raw):
    root = tmp_path_factory.mktemp("cape_packed")
    V = len(raw["truth"]["verts"])
    truth = fx.write_packed(str(root / "packed"), V)
    return str(root / "packed"), truth


def test_packed_conversion(raw, packed, tmp_path):
    data, truth = packed
    meta = convert(data, str(tmp_path / "o"), smpl_model=raw["model"], faces=raw["faces"])
    assert meta["cape_layout"] == "packed" and meta["sequence_ids"] == {"train": "pseudo", "test": "pseudo"}
    for phase in ("train", "test"):
        d = read_dataset(str(tmp_path / "o"), phase)
        t = truth[phase]
        np.testing.assert_array_equal(d.disp, t["disp"])
        np.testing.assert_allclose(d.pose, t["pose"], atol=1e-6)
        np.testing.assert_allclose(d.rot, t["rot"], atol=1e-5)
        np.testing.assert_array_equal(d.clo_label, t["clo_label"])
        # pseudo-sequences recovered from the pose jumps
        got = [tuple(np.flatnonzero(d.seq == k)[[0, -1]] + [0, 1]) for k in range(len(meta["phases"][phase]["sequences"]))]
        assert got == [tuple(b) for b in t["bounds"]]
    body = Body.load(str(tmp_path / "o" / "body.npz"))
    np.testing.assert_allclose(body.vertices, raw["model_dict"]["v_template"], atol=1e-6)  # template: smpl
    assert body.topology_hash == meta["topology_hash"]


def test_packed_sidecar_and_errors(raw, tmp_path, capsys):
    V = len(raw["truth"]["verts"])
    data = tmp_path / "p"
    truth = fx.write_packed(str(data), V, sidecar=True, seq_lengths={"train": [6, 6], "test": [5]})
    rc, _ = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 0
    meta = json.loads((tmp_path / "o" / "meta.json").read_text())
    assert meta["phases"]["train"]["sequences"] == ["train/seq0100", "train/seq0101"]
    rot = truth["test"]["rot"].copy()
    rot[2, 9 * 16] += 0.5  # L_Shoulder, a conditioning joint
    np.save(data / "test_rot.npy", rot)
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "test_rot.npy" in err and "L_Shoulder" in err
    np.save(data / "test_rot.npy", truth["test"]["rot"])
    disp = truth["test"]["disp"].copy()
    disp[3, 0, 0] = np.nan
    np.save(data / "test_disp.npy", disp)
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "test_disp.npy" in err and "row 3" in err
    np.save(data / "test_disp.npy", disp[:, :-1])
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "vertex count mismatch" in err
    os.remove(data / "test_clo_label.npy")
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "missing test_clo_label.npy" in err
    rc, err = _cli(["--data", data, "--out", data, "--packed", "--smpl-model", raw["model"]], capsys)
    assert rc == 2 and "must not be the data folder" in err
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--packed", "--smpl-model", raw["model"], "--subjects", "00032"], capsys)
    assert rc == 2 and "only for the raw release" in err


def test_pseudo_sequence_ids():
    rng = np.random.default_rng(0)
    a = rng.normal(scale=0.5, size=72) + np.arange(20)[:, None] * 0.01
    b = rng.normal(scale=0.5, size=72) + np.arange(7)[:, None] * 0.01
    ids = pseudo_sequence_ids(np.concatenate([a, b, a[:5]]))
    assert ids.tolist() == [0] * 20 + [1] * 7 + [2] * 5
    lab = np.zeros((32, 4))
    lab[:10, 0] = lab[10:, 1] = 1
    assert np.unique(pseudo_sequence_ids(np.concatenate([a, b, a[:5]]), lab)).size == 4


def test_module_cli_runs(raw, tmp_path):
    """`python -m capenet.data.cape` end to end: exit 0, then a one-line error, exit 2."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    cmd = [sys.executable, "-m", "capenet.data.cape", "--data", raw["data"], "--out", str(tmp_path / "o"),
           "--smpl-model", raw["model"], "--faces", raw["faces"], "--test-subjects", "00096", "--quiet"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "train frames" in r.stdout
    r = subprocess.run(cmd[:4] + [str(tmp_path / "missing")] + cmd[5:], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such folder" in r.stderr


# ----------------------------------------------------------------------------- the official layouts
@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """A raw release laid out as the official code reads it (fixtures_cape.OFFICIAL_RELEASE), its
    fake SMPL model (whose f is in another row order than misc/smpl_tris.npy)."""
    root = tmp_path_factory.mktemp("cape_official")
    data = root / "cape_release"
    truth = fx.write_official_release(str(data))
    np.savez(root / "SMPL_FAKE.npz", **fx.fake_smpl_model(truth["verts"], truth["faces"]))
    return {"root": root, "data": str(data), "truth": truth, "model": str(root / "SMPL_FAKE.npz")}


def _copy(src, tmp_path, name="release"):
    import shutil

    shutil.copytree(src, tmp_path / name)
    return tmp_path / name


def _phase_sets(meta):
    return {ph: set(meta["phases"][ph]["sequences"]) for ph in ("train", "test")}


def test_official_split_and_gender(official, tmp_path):
    """The official protocol by default: per gender, the official subjects, test motions, trial
    rules and excluded motions; male unless --gender says otherwise."""
    meta = convert(official["data"], str(tmp_path / "m"), smpl_model=official["model"])
    assert meta["split"]["method"] == "official" and meta["gender"] == "male"
    assert _phase_sets(meta) == fx.OFFICIAL_SPLIT["male"]
    reasons = {s["sequence"]: s["reason"] for s in meta["skipped"]}
    assert "excluded" in reasons["00032/shortshort_jumping_jacks"] and "excluded" in reasons["00122/longlong_running_on_the_spot"]
    assert "neither official subject list" in reasons["00096/longlong_hips"]  # male, but not an official subject
    assert reasons["00159/shortshort_squats"] == "subject 00159 is female"
    meta = convert(official["data"], str(tmp_path / "f"), smpl_model=official["model"], gender="female")
    assert _phase_sets(meta) == fx.OFFICIAL_SPLIT["female"] and meta["subjects"] == ["00134", "00159"]
    reasons = {s["sequence"]: s["reason"] for s in meta["skipped"]}
    assert "trial 1 of an unseen test motion" in reasons["00134/longlong_twist_trial1"]
    assert "neither official female motion list" in reasons["00134/longlong_athletics_trial2"]
    assert "neither official female motion list" in reasons["00134/longlong_babysit_trial1"]
    meta = convert(official["data"], str(tmp_path / "a"), smpl_model=official["model"], gender="all")
    both = {ph: fx.OFFICIAL_SPLIT["male"][ph] | fx.OFFICIAL_SPLIT["female"][ph] for ph in ("train", "test")}
    assert _phase_sets(meta) == both
    assert meta["genders"] == {s: fx.OFFICIAL_GENDERS[s] for s in meta["subjects"]}
    # the official phases' frames are the folders' frames, first and last 2 dropped
    d = read_dataset(str(tmp_path / "a"), "test")
    k = meta["phases"]["test"]["sequences"].index("00134/longlong_climb_trial2")
    t = official["truth"]["seqs"]["00134/longlong_climb_trial2"]
    np.testing.assert_allclose(d.disp[d.seq == k], t["v_cano"][2:-2] - official["truth"]["minimal"]["00134"], atol=1e-6)


def test_gender_filter_reads_subj_genders(official, tmp_path):
    """--gender keeps the subjects misc/subj_genders.pkl gives that gender, in any split."""
    for g, want in (("male", {"00032", "00096", "00122"}), ("female", {"00134", "00159"}),
                    ("all", {"00032", "00096", "00122", "00134", "00159"})):
        plan = plan_raw(official["data"], gender=g, split="random", test_fraction=0.3)
        assert set(plan.subjects) == want, g
        assert plan.genders_source == "misc/subj_genders.pkl"
    # 00096 is male only by the pkl: without it its gender is unknown and it is left out
    data = _copy(official["data"], tmp_path)
    os.remove(data / "misc" / "subj_genders.pkl")
    plan = plan_raw(str(data), gender="male", split="random", test_fraction=0.3)
    assert set(plan.subjects) == {"00032", "00122"} and "official subject lists" in plan.genders_source
    assert {"sequence": "00096/longlong_hips", "reason": "gender of subject 00096 unknown (not in misc/subj_genders.pkl)"} in plan.skipped
    # a gender list that contradicts the official lists is not the release's
    with open(data / "misc" / "subj_genders.pkl", "wb") as fh:
        pickle.dump(dict(fx.OFFICIAL_GENDERS, **{"00032": "female"}), fh, protocol=2)
    with pytest.raises(CapeDataError, match="subject 00032 is female, but the official male protocol lists it"):
        plan_raw(str(data))
    # restricted unpickling: plain strings only
    with open(data / "misc" / "subj_genders.pkl", "wb") as fh:
        pickle.dump({"00032": _Evil()}, fh, protocol=2)
    with pytest.raises(CapeDataError, match="a gender list holds only strings, not loading it"):
        plan_raw(str(data))
    with open(data / "misc" / "subj_genders.pkl", "wb") as fh:
        pickle.dump({b"00032": b"male", "00122": "Male "}, fh, protocol=2)  # bytes (py2 str), odd case
    assert load_subject_genders(str(data / "misc" / "subj_genders.pkl")) == {"00032": "male", "00122": "male"}


def test_extra_outfit_folders_are_skipped(official, tmp_path, capsys):
    """Outfits other than the four types are left out with a one-line count per prefix;
    --outfit-map still maps them."""
    rc = cli_main(["--data", official["data"], "--out", str(tmp_path / "o"), "--smpl-model", official["model"],
                  "--gender", "all", "--split", "random", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    meta = json.loads((tmp_path / "o" / "meta.json").read_text())
    assert meta["skipped_outfits"] == {"blazerlong": 1, "poloshort": 1, "shirtshort": 1}
    assert not [n for n in meta["sequences"] if n.split("/")[1].split("_")[0] not in OUTFITS]
    line = [ln for ln in out.splitlines() if "other outfits" in ln]
    assert line == ["left out 3 sequence folders of other outfits (blazerlong 1, poloshort 1, shirtshort 1); "
                    "--outfit-map NAME=OUTFIT maps them"]
    meta = convert(official["data"], str(tmp_path / "p"), smpl_model=official["model"], outfit_map="poloshort=shortshort")
    assert "00032/poloshort_basketball" in meta["phases"]["train"]["sequences"]  # basketball: an official train motion
    assert meta["skipped_outfits"] == {"shirtshort": 1}  # (blazerlong is female: not in the male conversion)
    d = read_dataset(str(tmp_path / "p"), "train")
    k = meta["phases"]["train"]["sequences"].index("00032/poloshort_basketball")
    assert (d.clo_label[d.seq == k] == [0, 1, 0, 0]).all()


def _truncate(path):
    blob = open(path, "rb").read()
    with open(path, "wb") as fh:
        fh.write(blob[:len(blob) // 3])


def test_corrupt_frames_are_skipped_and_counted(official, tmp_path, capsys):
    """Unreadable frames (a truncated file; a NaN vertex, found only while reading) are skipped
    and counted in meta.json; past --max-bad-frames the conversion fails and names one."""
    data = _copy(official["data"], tmp_path)
    truth = official["truth"]["seqs"]
    trunc = truth["00032/longlong_ATUsquat"]["files"][3]
    nan = truth["00159/shortshort_squats"]["files"][2]
    _truncate(data / os.path.relpath(trunc, official["data"]))
    f = data / os.path.relpath(nan, official["data"])
    with np.load(f) as z:
        d = dict(z)
    d["v_cano"][5, 2] = np.nan
    np.savez(f, **d)
    opts = dict(smpl_model=official["model"], gender="all", split="random", test_fraction=0.0)
    meta = convert(str(data), str(tmp_path / "o"), max_bad_frames=0.05, **opts)
    bad = meta["bad_frames"]
    n = sum(len(t["files"]) - 4 for k, t in truth.items() if t["outfit"] is not None)  # 16 sequences × 3 frames
    assert bad["count"] == 2 and bad["of_frames"] == n == 48 and bad["max_fraction"] == 0.05
    assert {b["file"]: b["reason"].split(" (")[0] for b in bad["files"]} == {
        os.path.relpath(trunc, official["data"]): "not a readable frame file",
        os.path.relpath(nan, official["data"]): "v_cano contains NaN or infinity"}
    tr = read_dataset(str(tmp_path / "o"), "train")
    assert len(tr) == n - 2 and np.isfinite(tr.disp).all()
    names = meta["phases"]["train"]["sequences"]
    for name, lost in (("00032/longlong_ATUsquat", 3), ("00159/shortshort_squats", 2)):
        k = names.index(name)
        keep = [i for i in range(2, 5) if i != lost]
        t = truth[name]
        np.testing.assert_allclose(tr.disp[tr.seq == k], t["v_cano"][keep] - official["truth"]["minimal"][t["subject"]], atol=1e-6)
        info = meta["phases"]["train"]["info"][k]
        assert info["bad_frames_skipped"] == 1
    # past the default 1 %: a clear one-line failure before anything is written (the truncated
    # file is found by the check ahead of writing), the previous dataset left alone
    before = (tmp_path / "o" / "meta.json").read_text()
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", official["model"], "--gender", "all",
                    "--split", "random", "--test-fraction", "0"], capsys)
    assert rc == 2 and "\n" not in err
    assert "1 of 48 frames (2.08 %) are unreadable or corrupt, more than --max-bad-frames 0.01 (1 %) skips" in err
    assert f"the first: {data / os.path.relpath(trunc, official['data'])}: not a readable frame file" in err
    # the NaN alone (2.08 % too) is found only while writing; it fails the same way
    np.savez(data / os.path.relpath(trunc, official["data"]), **dict(np.load(trunc)))
    rc, err = _cli(["--data", data, "--out", tmp_path / "o", "--smpl-model", official["model"], "--gender", "all",
                    "--split", "random", "--test-fraction", "0"], capsys)
    assert rc == 2 and "1 of 48 frames" in err and f"{f}: v_cano contains NaN or infinity" in err
    assert (tmp_path / "o" / "meta.json").read_text() == before
    # within the threshold given as a percentage, from the command line
    rc, _ = _cli(["--data", data, "--out", tmp_path / "o2", "--smpl-model", official["model"], "--gender", "all",
                  "--split", "random", "--test-fraction", "0", "--max-bad-frames", "5%"], capsys)
    assert rc == 0 and json.loads((tmp_path / "o2" / "meta.json").read_text())["bad_frames"]["count"] == 1


def test_release_faces_fps_and_clothing_vertices(official, tmp_path):
    """misc/smpl_tris.npy gives the faces, meta records 60 fps, a clothing-vertex index file is
    recorded in the dataset."""
    V = len(official["truth"]["verts"])
    idx = np.array([5, 3, 3, 17, 100, V - 1])
    np.save(tmp_path / "clothing_verts_idx.npy", idx)
    out = str(tmp_path / "o")
    meta = convert(official["data"], out, smpl_model=official["model"], clothing_verts=str(tmp_path / "clothing_verts_idx.npy"))
    body = Body.load(os.path.join(out, meta["body"]))
    assert np.array_equal(body.faces, official["truth"]["smpl_tris"]) and meta["faces_source"].endswith("misc/smpl_tris.npy")
    assert meta["topology_hash"] == topology_hash(official["truth"]["smpl_tris"])
    assert meta["fps"] == 60.0
    assert meta["clothing_vertices"]["count"] == 5
    assert np.load(os.path.join(out, "clothing_vertices.npy")).tolist() == [3, 5, 17, 100, V - 1]
    mask = recorded_clothing(out, V)
    assert mask.shape == (V,) and np.flatnonzero(mask).tolist() == [3, 5, 17, 100, V - 1]
    # evaluation measures on that set (else on every vertex the garments cover)
    from capenet.evaluate import clothing_vertices

    train = read_dataset(out, "train")
    named, source = clothing_vertices(train, data_dir=out)
    assert source == "dataset" and np.array_equal(named, mask)
    derived, source = clothing_vertices(train)
    assert source == "coverage" and derived.sum() > 5
    # found in the release's misc/ as well; an index outside the mesh is refused
    data = _copy(official["data"], tmp_path)
    np.save(data / "misc" / "clothing_verts_idx.npy", np.arange(10))
    meta = convert(str(data), str(tmp_path / "o2"), smpl_model=official["model"])
    assert meta["clothing_vertices"]["count"] == 10
    np.save(data / "misc" / "clothing_verts_idx.npy", np.array([0, V]))
    with pytest.raises(CapeDataError, match="outside the"):
        convert(str(data), str(tmp_path / "o3"), smpl_model=official["model"])
    meta = convert(official["data"], out, smpl_model=official["model"])  # none recorded: none left behind
    assert meta["clothing_vertices"] is None and recorded_clothing(out, V) is None
    assert not os.path.exists(os.path.join(out, "clothing_vertices.npy"))


def test_official_packed_layout(official, tmp_path):
    """Packed files in the official per-phase folders and flat give the same dataset; the
    sequences come from stats.txt."""
    V = len(official["truth"]["verts"])
    ds = tmp_path / "datasets" / "dataset_male_4clotypes"
    broken = {"train": ["/x/sequences/00122/longlong_hips/longlong_hips.000004.npz"]}
    truth = fx.write_official_packed(str(ds), V, broken=broken)
    assert (ds / "train" / "train_disp.npy").is_file() and not (ds / "train_disp.npy").exists()
    assert detect_layout(str(ds)) == "packed"
    meta = convert(str(ds), str(tmp_path / "o"), smpl_model=official["model"], faces=official["data"] + "/misc/smpl_tris.npy")
    assert meta["cape_layout"] == "packed" and meta["phase_folders"] == {"train": "train", "test": "test"}
    assert meta["sequence_ids"] == {"train": "stats.txt", "test": "stats.txt"}
    assert meta["notes"]["train"]["broken_frames_when_packed"] == broken["train"]
    for phase in ("train", "test"):
        d = read_dataset(str(tmp_path / "o"), phase)
        t = truth[phase]
        assert meta["phases"][phase]["sequences"] == t["names"]
        got = [tuple(np.flatnonzero(d.seq == k)[[0, -1]] + [0, 1]) for k in range(len(t["names"]))]
        assert got == [tuple(b) for b in t["bounds"]]
        np.testing.assert_allclose(d.disp, t["disp"], atol=1e-7)
        np.testing.assert_allclose(d.pose, t["pose"], atol=1e-6)
        np.testing.assert_array_equal(d.clo_label, t["clo_label"])
    flat = tmp_path / "flat"
    fx.write_official_packed(str(flat), V, flat=True, broken=broken)
    meta2 = convert(str(flat), str(tmp_path / "o2"), smpl_model=official["model"], faces=official["data"] + "/misc/smpl_tris.npy")
    assert meta2["phase_folders"] == {"train": ".", "test": "."} and meta2["sequences"] == meta["sequences"]
    for name in sorted(os.listdir(tmp_path / "o")):
        if name.endswith(".npy") or name == "body.npz":
            assert (tmp_path / "o" / name).read_bytes() == (tmp_path / "o2" / name).read_bytes(), name
    # a stats.txt that does not fit the files is ignored (pseudo-sequences), with a note
    lines = (ds / "stats.txt").read_text().replace("1 - 12: 00032 ATUsquat", "1 - 11: 00032 ATUsquat")
    (ds / "stats.txt").write_text(lines)
    meta3 = convert(str(ds), str(tmp_path / "o3"), smpl_model=official["model"], faces=official["data"] + "/misc/smpl_tris.npy")
    assert meta3["sequence_ids"]["train"] == "pseudo" and "do not follow" in meta3["notes"]["train"]["stats_txt_ignored"]
    with pytest.raises(CapeDataError, match="no CAPE data"):
        detect_layout(str(tmp_path / "datasets"))
