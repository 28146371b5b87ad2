"""ONNX export parity and the model-bundle loader's validation (one clear error per defect)."""
import json
import os
import shutil

import numpy as np
import pytest
import torch

from cape_addon.core.body import Body
from cape_addon.core.bundle import BundleError, load_bundle, read_manifest
from cape_addon.core.npzio import load_npz, save_npz
from cape_addon.core.runtime import Decoder, encode, outfit_one_hot, sample_z

BUNDLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "models", "cape-anny-default")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, body, body_hier):
    """A randomly initialised default-config network on the body (offsets of a few cm, like
    clothing), and its exported bundle."""
    from capenet.config import load_config
    from capenet.export import ROOT, untrained_model, write_bundle

    torch.manual_seed(3)
    cfg = load_config(os.path.join(ROOT, "configs", "default.toml"))
    # untrained, the shipped output scale (0.01) gives sub-mm offsets; 0.5 keeps a scale other
    # than 1 in the exported graph and offsets of clothing size
    cfg.network.dec_output_scale = 0.5
    cfg.network.motion_window_s = 0.0  # a pose-only bundle (the motion one: exported_motion below)
    model = untrained_model(body_hier, cfg.network)
    out = str(tmp_path_factory.mktemp("export") / "bundle")
    write_bundle(model, body, out, "test", trained=False, provenance={"data": "none"}, metrics={})
    return model, load_bundle(out)


@pytest.mark.parametrize("B", [1, 8])
def test_decoder_parity_torch_vs_onnxruntime(exported, B):
    model, bundle = exported
    g = torch.Generator().manual_seed(B)
    z = torch.randn(B, 18, generator=g)
    pose = torch.randn(B, 126, generator=g)
    outfit = torch.nn.functional.one_hot(torch.arange(B) % 4, 4).float()
    with torch.no_grad():
        want = model.decoder(z, pose, outfit).numpy()
    got = Decoder(bundle, max_batch=B).decode(z.numpy(), pose.numpy(), outfit.numpy())
    assert got.shape == (B, 13718, 3)
    assert np.abs(want).max() > 2e-2, "the comparison must be on clothing-sized offsets"
    assert np.abs(got - want).max() < 1e-5


def test_encoder_parity_and_dynamic_batch(exported):
    model, bundle = exported
    x = 0.02 * torch.randn(3, 13718, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mu, logvar = model.encoder(x)
    m, lv = encode(bundle, x.numpy())
    assert np.abs(m - mu.numpy()).max() < 1e-5 and np.abs(lv - logvar.numpy()).max() < 1e-5


def test_shipped_bundle_loads_and_runs():
    bundle = load_bundle(BUNDLE)
    m = bundle.manifest
    assert m["vertex_count"] == bundle.body.n_vertices == 13718
    assert m["outfits"] == ["shortlong", "shortshort", "longshort", "longlong"]
    assert len(m["condition_joints"]) == 14 and m["units"] == "metres"
    if not bundle.trained:
        assert "UNTRAINED" in m["description"]
    z = sample_z(7, bundle.latent_size)
    np.testing.assert_array_equal(z, sample_z(7, bundle.latent_size))
    assert not np.array_equal(z, sample_z(8, bundle.latent_size))
    pose = np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (2, 14))
    out = Decoder(bundle).decode(z, pose, outfit_one_hot(bundle, "longlong", 2))
    assert out.shape == (2, 13718, 3) and np.isfinite(out).all()


# ---------------------------------------------------------------- defects
@pytest.fixture
def copy(tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(BUNDLE, dst)
    return dst


def edit_manifest(path, **changes):
    m = json.loads((path / "bundle.json").read_text())
    m.update(changes)
    (path / "bundle.json").write_text(json.dumps(m))


def fake_onnx(path, inputs, outputs):
    """A tiny valid ONNX model with the given (name, shape) inputs and outputs."""
    import onnx
    from onnx import TensorProto, helper

    vi = lambda n, s: helper.make_tensor_value_info(n, TensorProto.FLOAT, s)  # noqa: E731
    nodes = []
    for i, (name, shape) in enumerate(outputs):
        nodes.append(helper.make_node("ConstantOfShape", [f"shape{i}"], [name]))
    inits = [helper.make_tensor(f"shape{i}", TensorProto.INT64, [len(s)], [1 if isinstance(d, str) else d for d in s])
             for i, (_, s) in enumerate(outputs)]
    graph = helper.make_graph(nodes, "fake", [vi(n, s) for n, s in inputs], [vi(n, s) for n, s in outputs], inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


#: the decoder's extra inputs when the shipped bundle has a motion input (the fake graphs keep them,
#: so that each defect below is the only one)
_SHIPPED = json.load(open(os.path.join(BUNDLE, "bundle.json")))
MOTION_IO = ([("motion", ["B", _SHIPPED["motion"]["size"]]), ("dynamics", ["B", 1])] if "motion" in _SHIPPED else [])

DEFECTS = {
    "missing decoder": (lambda p: os.remove(p / "decoder.onnx"), "missing file decoder.onnx"),
    "missing body": (lambda p: os.remove(p / "body.npz"), "missing file body.npz"),
    "missing manifest": (lambda p: os.remove(p / "bundle.json"), "missing file bundle.json"),
    "broken json": (lambda p: (p / "bundle.json").write_text("{ not json"), "not valid JSON"),
    "corrupt onnx": (lambda p: (p / "decoder.onnx").write_bytes((p / "decoder.onnx").read_bytes()[:5000]), "decoder.onnx is not a loadable ONNX model"),
    "unknown version": (lambda p: edit_manifest(p, format_version=99), "unknown format version 99"),
    "path climbs out": (lambda p: edit_manifest(p, body="../../etc/passwd"), "body '../../etc/passwd' is not a file inside the bundle folder"),
    "absolute path": (lambda p: edit_manifest(p, decoder="/etc/passwd"), "decoder '/etc/passwd' is not a file inside the bundle folder"),
    "vertex count": (lambda p: edit_manifest(p, vertex_count=6890), "vertex count mismatch"),
    "topology hash": (lambda p: edit_manifest(p, topology_hash="sha256:" + "0" * 64), "topology hash mismatch"),
    "huge latent size": (lambda p: edit_manifest(p, latent_size=10**9), "latent_size is 1,000,000,000, beyond the 4,096"),
    "huge vertex count": (lambda p: edit_manifest(p, vertex_count=10**10), "vertex_count is 10,000,000,000, beyond"),
    "huge outfit list": (lambda p: edit_manifest(p, outfits=[f"o{i}" for i in range(10**4)]), "outfits has 10,000, beyond"),
    "missing key": (lambda p: edit_manifest(p, outfits=None) or _drop_key(p, "outfits"), "lacks outfits"),
    "nan template": (lambda p: _nan_body(p), "NaN"),
    "wrong input names": (lambda p: fake_onnx(p / "decoder.onnx", [("z", ["B", 18]), ("theta", ["B", 126]), ("outfit", ["B", 4])] + MOTION_IO, [("offsets", ["B", 13718, 3])]),
                          r"decoder.onnx has inputs \['z', 'theta', 'outfit'(, 'motion', 'dynamics')?\], expected \['z', 'pose', 'outfit'"),
    "wrong pose width": (lambda p: fake_onnx(p / "decoder.onnx", [("z", ["B", 18]), ("pose", ["B", 72]), ("outfit", ["B", 4])] + MOTION_IO, [("offsets", ["B", 13718, 3])]),
                         r"decoder.onnx input 'pose' has shape \['B', 72\], expected \['B', 126\]"),
    "wrong output vertices": (lambda p: fake_onnx(p / "decoder.onnx", [("z", ["B", 18]), ("pose", ["B", 126]), ("outfit", ["B", 4])] + MOTION_IO, [("offsets", ["B", 6890, 3])]),
                              r"decoder.onnx output 'offsets' has shape \[.*6890, 3\], expected \['B', 13718, 3\]"),
    "wrong encoder outputs": (lambda p: fake_onnx(p / "encoder.onnx", [("offsets", ["B", 13718, 3])], [("mu", ["B", 18]), ("logvar", ["B", 18])]),
                              r"encoder.onnx has outputs \['mu', 'logvar'\]"),
}


if MOTION_IO:  # a manifest that declares a motion input, with a decoder that lacks it
    DEFECTS["decoder without its motion inputs"] = (
        lambda p: fake_onnx(p / "decoder.onnx", [("z", ["B", 18]), ("pose", ["B", 126]), ("outfit", ["B", 4])], [("offsets", ["B", 13718, 3])]),
        r"decoder.onnx has inputs \['z', 'pose', 'outfit'\], expected \['z', 'pose', 'outfit', 'motion', 'dynamics'\]")


def _drop_key(p, key):
    m = json.loads((p / "bundle.json").read_text())
    del m[key]
    (p / "bundle.json").write_text(json.dumps(m))


def _nan_body(p):
    d = load_npz(p / "body.npz")
    d["vertices"] = d["vertices"].copy()
    d["vertices"][100, 1] = np.nan
    save_npz(p / "body.npz", d)


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_each_defect_gives_its_own_clear_error(copy, defect):
    make, message = DEFECTS[defect]
    load_bundle(copy)  # the copy is good before the defect
    make(copy)
    with pytest.raises(BundleError, match=message) as err:
        load_bundle(copy)
    assert str(copy) in str(err.value)  # the message names the bundle


def test_manifest_is_enough_to_run_the_decoder():
    """Any ONNX client can run a bundle from its manifest alone."""
    import onnxruntime as ort

    m = read_manifest(BUNDLE)
    s = ort.InferenceSession(os.path.join(BUNDLE, m["decoder"]), providers=["CPUExecutionProvider"])
    feeds = {"z": np.zeros((1, m["latent_size"]), np.float32),
             "pose": np.tile(np.eye(3, dtype=np.float32).ravel(), len(m["condition_joints"]))[None],
             "outfit": np.eye(len(m["outfits"]), dtype=np.float32)[:1]}
    if "motion" in m:  # the motion input its manifest declares: standing still, full dynamics
        feeds.update(motion=np.zeros((1, m["motion"]["size"]), np.float32), dynamics=np.ones((1, 1), np.float32))
    assert list(feeds) == m["onnx"]["decoder_inputs"]
    (off,) = s.run(["offsets"], feeds)
    assert off.shape == (1, m["vertex_count"], 3)
    body = Body.load(os.path.join(BUNDLE, m["body"]))
    assert body.topology_hash == m["topology_hash"]


def test_flop_count_keeps_the_vertex_count_through_reshapes(tmp_path):
    """A per-vertex linear on vertex-major (V, B, C) features exported with a dynamic batch:
    2·V·B·C_in·C_out, not the batch-only count static shape inference gave."""
    import torch

    from capenet.flops import count_flops
    from capenet.nn.graph import VertexLinear

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = VertexLinear(8, 16)

        def forward(self, z):  # z: (B, 8) → tiled over 500 vertices → (B, 500, 16)
            x = z[None].expand(500, -1, -1)
            return self.lin(x).transpose(0, 1)

    path = str(tmp_path / "lin.onnx")
    torch.onnx.export(Net(), (torch.zeros(2, 8),), path, input_names=["z"], output_names=["y"],
                      dynamic_axes={"z": {0: "B"}, "y": {0: "B"}}, dynamo=False)
    r = count_flops(path, batch=3)
    assert r["gemm_flops"] == 2 * 500 * 3 * 8 * 16


@pytest.fixture(scope="module")
def exported_motion(tmp_path_factory, body, body_hier):
    """A random motion model (a dynamic head with a non-zero last layer) and its bundle."""
    from conftest import write_motion_bundle

    out = str(tmp_path_factory.mktemp("export") / "motion")
    return write_motion_bundle(out, body, body_hier, window_s=0.4), load_bundle(out)


def test_motion_bundle_declares_its_window_and_dynamics_scale_the_dynamic_part(exported_motion):
    from cape_addon.core.conditioning import condition_sequence

    model, bundle = exported_motion
    spec = bundle.motion
    assert bundle.manifest["motion"]["window_s"] == 0.4 and spec.samples == 6
    assert bundle.manifest["onnx"]["decoder_inputs"] == ["z", "pose", "outfit", "motion", "dynamics"]
    assert bundle.manifest["onnx"]["decoder_graph"] == "capenet.onnx_decoder"  # the hand-built graph passed parity
    g = np.random.default_rng(1)
    from cape_addon.core.rotations import axis_angle_to_matrix

    R = axis_angle_to_matrix(0.3 * np.cumsum(g.normal(size=(12, 24, 3)) * 0.2, axis=0))
    trans = np.cumsum(g.normal(size=(12, 3)) * 0.03, axis=0)
    inp = condition_sequence(bundle, R, trans, 30.0)
    z = np.tile(g.normal(size=(1, 18)).astype(np.float32), (12, 1))
    outfit = outfit_one_hot(bundle, 0, 12)
    dec = Decoder(bundle, max_batch=5)
    at = {a: dec.decode(z, inp["pose"], outfit, motion=inp["motion"], dynamics=a) for a in (0.0, 1.0, 2.0)}
    with torch.no_grad():  # PyTorch's decoder at the same inputs
        cond = np.concatenate([inp["pose"], inp["motion"], np.ones((12, 1), np.float32)], 1)
        want = model.decoder(torch.from_numpy(z), torch.from_numpy(cond), torch.from_numpy(outfit)).numpy()
        cond[:, -1] = 0
        static = model.decoder(torch.from_numpy(z), torch.from_numpy(cond), torch.from_numpy(outfit)).numpy()
    np.testing.assert_allclose(at[1.0], want, atol=1e-5)
    np.testing.assert_allclose(at[0.0], static, atol=1e-5)
    # the dynamic part is summed: it is linear in the amount, and zero without motion
    dyn = at[1.0] - at[0.0]
    assert np.abs(dyn).max() > 1e-3
    np.testing.assert_allclose(at[2.0] - at[0.0], 2 * dyn, atol=1e-5)
    np.testing.assert_array_equal(dec.decode(z, inp["pose"], outfit), at[0.0])
    with pytest.raises(ValueError, match="dynamics must be a number from 0 to 2"):
        dec.decode(z, inp["pose"], outfit, motion=inp["motion"], dynamics=3.0)


def test_a_malformed_motion_declaration_names_the_manifest(exported_motion, tmp_path):
    _, bundle = exported_motion
    bad = tmp_path / "bad"
    shutil.copytree(bundle.path, bad)
    m = json.loads((bad / "bundle.json").read_text())
    m["motion"]["samples"] = 10 ** 9
    (bad / "bundle.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"bundle.json: 'motion.samples' must be an integer from 1 to 64"):
        load_bundle(bad)
    m["motion"] = dict(bundle.manifest["motion"], window_s=0.2, samples=3, size=3 * 45)  # a window the network was not built for
    (bad / "bundle.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="decoder.onnx input 'motion' has shape"):
        load_bundle(bad)
