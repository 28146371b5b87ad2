"""The hand-built decoder graph (capenet.onnx_decoder) against the PyTorch network: at most
0.05 mm on every vertex, static vertex counts with a dynamic batch, the bundle export using it
(and falling back to the traced graph when it is wrong), old traced bundles still running, and
the runtime's non-spinning session for single frames."""
import glob
import os

import numpy as np
import onnx
import pytest
import torch

from capenet.onnx_decoder import export_decoder_fast, max_deviation_mm

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _randomised(model, seed=0):
    """Every GroupNorm affine (signs included), bias, the per-vertex output bias and the outfit
    masks random, and offsets of clothing size: a graph that drops or misplaces any of them
    is off by millimetres."""
    g = torch.Generator().manual_seed(seed)
    dec = model.decoder
    with torch.no_grad():
        for name, p in dec.named_parameters():
            if name.endswith("norm1.weight") or name.endswith("norm2.weight") or name.endswith("norm3.weight"):
                p.copy_((0.5 + torch.rand(p.shape, generator=g)) * torch.where(torch.rand(p.shape, generator=g) < 0.2, -1.0, 1.0))
            elif name.endswith(".bias"):
                p.copy_(0.3 * torch.randn(p.shape, generator=g))
        dec.out_bias.copy_(0.3 * torch.randn(dec.out_bias.shape, generator=g))
        dec.out_conv.lin.weight.mul_(20.0)
        dec.out_mask.copy_((torch.rand(dec.out_mask.shape, generator=g) < 0.7).float())
    return model.eval()


@pytest.fixture(scope="module")
def net(body_hier):
    from capenet.config import load_config
    from capenet.nn.model import CAPE

    torch.manual_seed(5)
    cfg = load_config(os.path.join(ROOT, "configs", "default.toml")).network
    cfg.output_mask = "outfit"
    cfg.motion_window_s = 0.0  # the pose-only graph (the motion branch: test_bundle's motion bundle)
    return _randomised(CAPE(body_hier, cfg))


@pytest.fixture(scope="module")
def fast_file(net, tmp_path_factory):
    f = str(tmp_path_factory.mktemp("fast") / "decoder.onnx")
    export_decoder_fast(net, f)
    return f


def test_clothing_sized_offsets(net):
    from capenet.onnx_decoder import parity_inputs

    z, p, o = parity_inputs(net.cfg, 4)
    with torch.no_grad():
        out = net.decoder(torch.from_numpy(z), torch.from_numpy(p), torch.from_numpy(o)).numpy()
    assert 1e-2 < np.abs(out).max() < 0.5  # centimetres: 0.05 mm is a real bound on them
    assert (out == 0).any()  # the outfit masks act


def test_within_0_05_mm_of_pytorch(net, fast_file):
    assert max_deviation_mm(net.decoder, fast_file, batches=(1, 5, 16)) <= 0.05


def test_static_vertex_counts_dynamic_batch(net, fast_file):
    import onnxruntime as ort

    m = onnx.load(fast_file)
    ops = {n.op_type for n in m.graph.node}
    assert not ops & {"Shape", "ConstantOfShape", "Expand", "Where"}, ops  # no traced shape arithmetic
    dims = [[d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in list(m.graph.input) + list(m.graph.output)]
    assert dims == [["batch", 18], ["batch", 126], ["batch", 4], ["batch", 13718, 3]]
    assert len(m.graph.node) < 1000
    s = ort.InferenceSession(fast_file, providers=["CPUExecutionProvider"])
    for B in (1, 3):
        feeds = {"z": np.zeros((B, 18), np.float32), "pose": np.tile(np.eye(3, dtype=np.float32).ravel(), (B, 14)),
                 "outfit": np.eye(4, dtype=np.float32)[[0] * B]}
        assert s.run(None, feeds)[0].shape == (B, 13718, 3)


def test_the_shipped_models_kept_weights():
    """With the shipped model's kept weights (models/weights, written by make bundle), the
    hand-built graph of that network is within 0.05 mm of it."""
    files = sorted(glob.glob(os.path.join(ROOT, "models", "weights", "*.npz")))
    if not files:
        pytest.skip("no kept weights under models/weights (make bundle writes them)")
    from capenet.checkpoint import load_weights

    for f in files:
        model, _ = load_weights(f)
        out = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"cape_fast_{os.getpid()}.onnx")
        try:
            export_decoder_fast(model, out)
            assert max_deviation_mm(model.decoder, out, batches=(1, 8)) <= 0.05, f
        finally:
            if os.path.exists(out):
                os.remove(out)


def test_bundle_ships_the_fast_graph_and_old_bundles_still_run(net, body, tmp_path):
    """write_bundle writes the hand-built decoder; a bundle with the traced decoder of the same
    network (every bundle before it) loads and decodes the same offsets."""
    import shutil

    from cape_addon.core.bundle import load_bundle, read_manifest, write_manifest
    from cape_addon.core.runtime import Decoder
    from capenet.export import export_decoder_traced, write_bundle
    from capenet.onnx_decoder import parity_inputs

    new = str(tmp_path / "new")
    write_bundle(net, body, new, "t", trained=False, provenance={"data": "none"}, metrics={})
    info = read_manifest(new)["onnx"]
    assert info["decoder_graph"] == "capenet.onnx_decoder" and info["decoder_parity_mm"] <= 0.05
    assert not any(n.op_type == "Shape" for n in onnx.load(os.path.join(new, "decoder.onnx")).graph.node)
    old = str(tmp_path / "old")
    shutil.copytree(new, old)
    export_decoder_traced(net, os.path.join(old, "decoder.onnx"))
    m = read_manifest(old)
    m["onnx"] = {k: v for k, v in m["onnx"].items() if not k.startswith("decoder_")}
    m["onnx"]["opset"] = 17
    write_manifest(old, m)
    z, p, o = parity_inputs(net.cfg, 3)
    a = Decoder(load_bundle(new)).decode(z, p, o)
    b = Decoder(load_bundle(old)).decode(z, p, o)
    assert np.linalg.norm(a - b, axis=-1).max() * 1000 <= 0.05


def test_a_wrong_graph_falls_back_to_the_traced_export(net, tmp_path, monkeypatch):
    """The export checks the hand-built graph against the network: one that dropped a
    GroupNorm's affine map is refused, and the traced decoder is written instead."""
    import capenet.onnx_decoder as od
    from capenet.export import export_decoder

    real = od.DecoderGraph.norm_relu

    def no_affine(self, x, norm, const=None):
        class Plain:  # the same GroupNorm without its affine map
            channels, groups, eps = norm.channels, norm.groups, norm.eps
            weight, bias = torch.ones(norm.channels), torch.zeros(norm.channels)
        return real(self, x, Plain if norm is net.decoder.blocks[2].norm2 else norm, const)

    monkeypatch.setattr(od.DecoderGraph, "norm_relu", no_affine)
    f = str(tmp_path / "decoder.onnx")
    assert max_deviation_mm(net.decoder, (export_decoder_fast(net, f), f)[1]) > 0.05
    with pytest.warns(UserWarning, match="failed its check"):
        info = export_decoder(net, f)
    assert info["decoder_graph"] == "traced"
    assert max_deviation_mm(net.decoder, f) <= 0.05  # the traced graph is right
    assert any(n.op_type == "Shape" for n in onnx.load(f).graph.node)


def test_single_frames_run_without_spinning(net, body, tmp_path):
    """Live preview decodes one frame at a time: its session's threads do not spin between
    frames (they would take the cores Blender's UI thread needs), and it runs on one thread
    unless more are asked for; batches keep spinning on the threads asked for."""
    from cape_addon.core.bundle import load_bundle
    from cape_addon.core.runtime import Decoder
    from capenet.export import write_bundle
    from capenet.onnx_decoder import parity_inputs

    out = str(tmp_path / "b")
    write_bundle(net, body, out, "t", trained=False, provenance={"data": "none"}, metrics={})
    dec = Decoder(load_bundle(out), threads=2)
    z, p, o = parity_inputs(net.cfg, 2)
    one, two = dec.decode(z[:1], p[:1], o[:1]), dec.decode(z, p, o)
    assert np.abs(one[0] - two[0]).max() < 1e-5
    spin = lambda s: s.get_session_options().get_session_config_entry("session.intra_op.allow_spinning")  # noqa: E731
    assert spin(dec.session_for(1)) == "0" and spin(dec.session_for(2)) == "1"
    assert dec.session_for(1).get_session_options().intra_op_num_threads == 2  # asked for 2
    auto = Decoder(load_bundle(out))  # threads 0: onnxruntime's default for batches, 1 for single frames
    assert auto.session_for(1).get_session_options().intra_op_num_threads == 1
    assert np.abs(auto.decode(z[:1], p[:1], o[:1]) - one).max() < 1e-5


def test_roofline_arithmetic(net):
    """bench's two-sided roofline: the minimum traffic counts every weight once per call and
    every layer's output twice per frame, and the bound is the slower of FLOPs and bytes."""
    from capenet.bench import decoder_min_bytes, roofline2_fps

    dec = net.decoder
    mb = decoder_min_bytes(dec)
    assert mb["weight_bytes"] == 4 * (sum(p.numel() for p in dec.parameters()) + dec.out_mask.numel())
    V0 = dec.graph.sizes[0]
    level0 = [b for b in dec.blocks if b.level == 0]
    per_block = 4 * 2 * V0 * sum(b.lin1.out_features + b.conv.c_out + b.lin2.out_features + b.skip.out_features for b in level0)
    assert mb["activation_bytes_per_frame"] > per_block + 4 * 2 * V0 * 3  # level 0 and the output alone
    F, W, A = 1e9, mb["weight_bytes"], mb["activation_bytes_per_frame"]
    assert roofline2_fps(F, W, A, 1e15, 10e9, 1) == pytest.approx(10e9 / (W + A))  # memory-bound
    assert roofline2_fps(F, W, A, 1e12, 1e15, 32) == pytest.approx(1e3)  # GEMM-bound
    assert roofline2_fps(F, W, A, 1e15, 10e9, 32) > roofline2_fps(F, W, A, 1e15, 10e9, 1)  # weights shared by a batch


def test_the_official_codes_decoder_options_export_within_0_05_mm(body_hier, tmp_path):
    """configs/paper.toml's decoder: normalised per vertex (random statistics), a LeakyReLU (0.2)
    after its FC, the condition tiled into the output layer and the dataset's clothing-vertex
    mask; the hand-built graph of it is within 0.05 mm, and each option changes the output
    (so the graph is checked against each)."""
    from capenet.config import load_config
    from capenet.nn.model import CAPE, set_normalization
    from capenet.onnx_decoder import parity_inputs

    cfg = load_config(os.path.join(ROOT, "configs", "default.toml")).network
    cfg.normalize, cfg.dec_fc_act, cfg.cond_into_output, cfg.leaky_slope, cfg.output_mask = "vertex", True, True, 0.2, "clothing"
    cfg.motion_window_s = 0.0  # the official network is pose-only
    torch.manual_seed(7)
    model = _randomised(CAPE(body_hier, cfg), seed=3)
    V = model.graph.sizes[0]
    g = torch.Generator().manual_seed(1)
    set_normalization(model, 0.01 * torch.randn(V, 3, generator=g), 0.002 + 0.01 * torch.rand(V, 3, generator=g))
    with torch.no_grad():  # the condition's share of the output layer as large as the features'
        model.decoder.out_conv.lin.weight.view(3, cfg.K, -1)[:, :, cfg.dec_channels[-1]:] *= 5
    f = str(tmp_path / "decoder.onnx")
    export_decoder_fast(model, f)
    assert max_deviation_mm(model.decoder, f, batches=(1, 4)) <= 0.05
    dec = model.decoder
    assert dec.out_conv.c_in == cfg.dec_channels[-1] + cfg.cond_dim and dec.fc_act.negative_slope == 0.2
    z, p, o = (torch.from_numpy(a) for a in parity_inputs(cfg, 3))
    with torch.no_grad():
        ref = dec(z, p, o)
        # the output layer's share of the condition acts; the statistics act
        w = dec.out_conv.lin.weight.clone()
        dec.out_conv.lin.weight.view(3, cfg.K, -1)[:, :, cfg.dec_channels[-1]:] = 0
        assert (dec(z, p, o) - ref).norm(dim=-1).max() > 1e-3
        dec.out_conv.lin.weight.copy_(w)
        dec.norm_mean.zero_()
        assert (dec(z, p, o) - ref).norm(dim=-1).max() > 1e-3


def test_a_tiled_constant_given_once_equals_its_concatenation(body_hier):
    """ChebConv's ``const``: channels the same on every vertex, given per example, give what the
    literal tiled concatenation gives (output-side recurrence, and the input-side fallback)."""
    from capenet.nn.graph import ChebConv, MeshGraph

    graph = MeshGraph(body_hier)
    torch.manual_seed(0)
    for c_in, c_out in ((40, 3), (4, 16)):
        conv = ChebConv(graph, 1, c_in + 8, c_out, 3)
        x, c = torch.randn(graph.sizes[1], 2, c_in), torch.randn(2, 8)
        lit = conv(torch.cat([x, c[None].expand(graph.sizes[1], -1, -1)], -1))
        assert torch.allclose(conv(x, c), lit, atol=1e-5), (c_in, c_out)
