"""``make bench``: how fast the default bundle dresses, against this machine's limits and
against Blender's cloth simulation. Writes ``bench/results.json`` and ``docs/performance.md``.

    python -m capenet.bench [--bundle models/cape-anny-default] [--threads 2] [--quick]

Every figure records its batch size, thread count and bundle.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _rate(fn, frames_per_call: int, seconds: float) -> float:
    fn()  # warm up
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        fn()
        n += 1
    return n * frames_per_call / (time.perf_counter() - t0)


def decoder_inputs(bundle, B: int, seed: int = 0) -> dict:
    """The decoder's feeds for B frames of the demo motion at 24 fps: z, pose, outfit, and for a
    bundle with a motion input each frame's window and dynamics 1 (``condition_sequence``)."""
    from cape_addon.core.conditioning import condition_sequence
    from cape_addon.core.motion import demo_motion
    from cape_addon.core.runtime import outfit_one_hot, sample_z

    poses, transl = demo_motion(max(B, 8), 24)
    inp = condition_sequence(bundle, bundle.body.smpl_pose_to_rotmats(poses), transl @ bundle.body.smpl_to_body.T, 24.0,
                             frames=np.arange(B))
    feeds = {"z": np.repeat(sample_z(seed, bundle.latent_size)[None], B, 0), "pose": inp["pose"],
             "outfit": outfit_one_hot(bundle, 0, B)}
    if "motion" in inp:
        feeds.update(motion=inp["motion"], dynamics=np.ones((B, 1), np.float32))
    return feeds


def torch_condition(feeds: dict):
    """(z, pose input, outfit) torch tensors of :func:`decoder_inputs` for a capenet decoder (a
    motion decoder takes [pose | motion | dynamics] as one input)."""
    import torch

    pose = np.concatenate([feeds["pose"]] + ([feeds["motion"], feeds["dynamics"]] if "motion" in feeds else []), axis=1)
    return torch.from_numpy(feeds["z"]), torch.from_numpy(pose), torch.from_numpy(feeds["outfit"])


def ort_session(model_file: str, threads: int):
    """An onnxruntime CPU session of ``model_file`` on ``threads`` intra-op threads."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model_file, so, providers=["CPUExecutionProvider"])


def bench_ort(bundle_dir: str, batches, threads: int, seconds: float, model_file: str | None = None) -> dict:
    from cape_addon.core.bundle import load_bundle

    bundle = load_bundle(bundle_dir)
    sess = ort_session(model_file or bundle.file("decoder"), threads)
    out = {}
    for B in batches:
        feeds = decoder_inputs(bundle, B)
        out[B] = _rate(lambda: sess.run(["offsets"], feeds), B, seconds)
    return out


def bench_side_by_side(files: dict, batches, threads: int, seconds: float, bundle_dir: str, rounds: int = 3) -> dict:
    """Frames/s of several decoder files ({name: path}) at each batch size, measured in turns
    (every file once per round, ``seconds / rounds`` each, ``rounds`` rounds) so that the
    machine's drifting load hits them alike; the median round of each. {name: {B: fps}}."""
    from cape_addon.core.bundle import load_bundle

    bundle = load_bundle(bundle_dir, check_networks=False)
    sessions = {k: ort_session(f, threads) for k, f in files.items()}
    feeds = {B: decoder_inputs(bundle, B) for B in batches}
    got = {k: {B: [] for B in batches} for k in files}
    for _ in range(rounds):
        for k, sess in sessions.items():
            for B in batches:
                got[k][B].append(_rate(lambda: sess.run(["offsets"], feeds[B]), B, seconds / rounds))
    return {k: {B: float(np.median(v)) for B, v in per.items()} for k, per in got.items()}


def single_frame_latency(model_file: str, bundle_dir: str, n: int = 30, gap_s: float = 0.01) -> dict:
    """Median ms of one batch-1 decode that follows ``gap_s`` of idle time (a frame change
    during playback), for the session settings live preview could use: 2 threads spinning
    (onnxruntime's default), 2 threads not spinning (the add-on's choice for single frames), 1
    thread. Measured in turns."""
    import onnxruntime as ort

    from cape_addon.core.bundle import load_bundle

    bundle = load_bundle(bundle_dir, check_networks=False)
    feeds = decoder_inputs(bundle, 1)
    cfgs = {"t2_spin": (2, "1"), "t2_nospin": (2, "0"), "t1": (1, "1")}
    sessions = {}
    for k, (t, spin) in cfgs.items():
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = t, 1
        so.add_session_config_entry("session.intra_op.allow_spinning", spin)
        sessions[k] = ort.InferenceSession(model_file, so, providers=["CPUExecutionProvider"])
    times = {k: [] for k in cfgs}
    for i in range(n + 2):
        for k, sess in sessions.items():
            time.sleep(gap_s)
            t0 = time.perf_counter()
            sess.run(["offsets"], feeds)
            if i >= 2:
                times[k].append(time.perf_counter() - t0)
    return {f"single_frame_ms_{k}": 1000 * float(np.median(v)) for k, v in times.items()}


def memory_bandwidth(threads: int, seconds: float = 3.0) -> float:
    """Bytes/s of a STREAM triad ``a = b + s·c`` (torch, ``threads`` threads) on float32 arrays
    several times larger than the last-level cache (between 256 MiB and 1 GiB each); 12 bytes
    counted per element (two reads, one write), the best of the runs."""
    import torch

    torch.set_num_threads(threads)
    llc = 0
    for idx in range(4, -1, -1):  # the largest cache level the kernel reports
        f = f"/sys/devices/system/cpu/cpu0/cache/index{idx}/size"
        if os.path.isfile(f):
            txt = open(f).read().strip().upper()
            mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(txt[-1], 1)
            llc = max(llc, int(txt.rstrip("KMG")) * mult)
    n = int(min(max(4 * llc, 1 << 28), 1 << 30)) // 4
    b, c = torch.rand(n), torch.rand(n)
    a = torch.zeros(n)  # every page touched before the timing
    torch.add(b, c, alpha=3.0, out=a)
    best, t_end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < t_end or best == 0.0:
        t0 = time.perf_counter()
        torch.add(b, c, alpha=3.0, out=a)
        best = max(best, 12.0 * n / (time.perf_counter() - t0))
    return best


def decoder_min_bytes(decoder) -> dict:
    """The least memory traffic of one decode: the weights read once (per call, so divided
    among a batch's frames) and every layer's output written once and read once (per frame).
    Layers: the condition MLP, the FC, the 1×1 convolution, per residual block the up-sampled
    input (first block of a level), both linear layers, the Chebyshev convolution and the skip
    layer, and the output layer; the inputs are read once. Index tables are not counted.
    Returns {"weight_bytes", "activation_bytes_per_frame"}."""
    cfg, sizes = decoder.cfg, decoder.graph.sizes
    weights = sum(p.numel() for p in decoder.parameters()) + (decoder.out_mask.numel() if decoder.masked else 0)
    outs = [cfg.pose_hidden, cfg.pose_emb, cfg.outfit_emb]
    outs += [sizes[decoder.top] * cfg.dec_fc, sizes[decoder.top] * decoder.conv1x1.out_features]
    for blk in decoder.blocks:
        V = sizes[blk.level]
        if blk.upsample_from is not None:
            outs.append(V * blk.c_in)
        outs += [V * blk.lin1.out_features, V * blk.conv.c_out, V * blk.lin2.out_features, V * blk.skip.out_features]
    outs.append(sizes[0] * 3)
    inputs = cfg.nz + cfg.pose_dim + cfg.n_outfits
    return {"weight_bytes": 4 * weights, "activation_bytes_per_frame": 4 * (2 * sum(outs) + inputs)}


def roofline2_fps(flops: float, weight_bytes: float, act_bytes: float, gemm_rate: float, bandwidth: float, batch: int) -> float:
    """Frames/s of the two-sided roofline at ``batch``: one frame takes at least
    max(FLOPs / GEMM rate, bytes / memory bandwidth), its bytes being its share of the weights
    and its own activations."""
    return 1.0 / max(flops / gemm_rate, (weight_bytes / batch + act_bytes) / bandwidth)


def reference_network(bundle):
    """The bundle's network in PyTorch, for the reference export: the kept weights
    (``models/weights/<bundle name>.npz``, written by ``make bundle``) when they are there, else
    a network of the bundle's configuration at its initialisation (the same work and speed).
    Returns (CAPE, where its weights come from)."""
    from .export import body_hierarchy
    from .nn.model import CAPE, CapeConfig

    kept = os.path.join(ROOT, "models", "weights", f"{bundle.name}.npz")
    if os.path.isfile(kept):
        from .checkpoint import load_weights

        model, _ = load_weights(kept)
        if model.graph.sizes[0] == bundle.vertex_count:
            return model, os.path.relpath(kept, ROOT)
    return CAPE(body_hierarchy(bundle.body), CapeConfig.from_dict(bundle.manifest["network"])).eval(), "initialisation"


def reference_bundle(bundle, out_dir: str) -> tuple[str, object, str]:
    """A copy of the bundle whose decoder is the network exported as before 2026-12-16
    (:func:`capenet.export.export_decoder_traced`): the bench's reference. Returns (folder,
    the PyTorch network, where its weights come from)."""
    import shutil

    from .export import export_decoder_traced

    model, src = reference_network(bundle)
    shutil.copytree(bundle.path, out_dir)
    export_decoder_traced(model, os.path.join(out_dir, bundle.manifest["decoder"]))
    return out_dir, model, src


def quantize_int8(decoder_file: str, out_file: str) -> list[str]:
    """Dynamic int8 quantisation (onnxruntime) of the decoder's per-vertex linear layers only:
    MatMul/Gemm nodes whose weight is a 2-D initializer of at most 4,096 rows. The condition
    FC (27,440 outputs) and the weighted gathers stay float32 (quantising them moves vertices by
    centimetres). Returns the quantised node names."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    m = onnx.load(decoder_file)
    inits = {i.name: tuple(i.dims) for i in m.graph.initializer}
    pick = [n.name for n in m.graph.node if n.op_type in ("MatMul", "Gemm") and len(n.input) > 1
            and len(inits.get(n.input[1], ())) == 2 and max(inits[n.input[1]]) <= 4096]
    quantize_dynamic(decoder_file, out_file, weight_type=QuantType.QInt8, nodes_to_quantize=pick,
                     op_types_to_quantize=["MatMul", "Gemm"])
    return pick


def _reduced_variant(bundle_dir: str, model_file: str, threads: int, seconds: float, fp32_fps: dict,
                     feeds: dict, ref: np.ndarray) -> dict:
    """Speed at batch 1 and 32 of a reduced-precision copy of the decoder, and its largest vertex
    deviation (mm) from ``ref``, the float32 decoder's offsets (B, V, 3) metres for ``feeds``."""
    fps = bench_ort(bundle_dir, (1, 32), threads, seconds, model_file=model_file)
    got = ort_session(model_file, threads).run(None, feeds)[0]
    dev = float(np.linalg.norm(got.astype(np.float32) - ref, axis=-1).max() * 1000) if np.isfinite(got).all() else float("inf")
    return {"fps_b1": fps[1], "fps_b32": fps[32], "max_dev_mm": dev, "speedup_b32": fps[32] / fp32_fps[32],
            "worth_it": bool(fps[32] > fp32_fps[32] * 1.05 and dev <= 1.0)}


def bf16_kernels() -> dict:
    """Which of the decoder's arithmetic ops onnxruntime's CPU provider can run in bfloat16
    (a one-node model per op; True where a session can be created)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    out = {}
    for op in ("MatMul", "Gemm", "Add", "Mul"):
        ins = [helper.make_tensor_value_info(n, TensorProto.BFLOAT16, [4, 4]) for n in "AB"]
        g = helper.make_graph([helper.make_node(op, ["A", "B"], ["Y"])], op, ins,
                              [helper.make_tensor_value_info("Y", TensorProto.BFLOAT16, None)])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        try:
            ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
            out[op] = True
        except Exception:  # NOT_IMPLEMENTED: no kernel registered for this type
            out[op] = False
    return out


def bench_reduced(bundle_dir: str, threads: int, seconds: float, fp32_fps: dict) -> dict:
    """The reduced-precision paths through onnxruntime: int8 (dynamic quantisation of the
    per-vertex linears) and float16 (the whole decoder, float32 inputs and outputs); bfloat16
    where the CPU provider has kernels for it. ``reduced_precision_choice`` is the fastest path
    within 1 mm of float32 and faster than it, else "fp32"."""
    import tempfile

    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    from cape_addon.core.bundle import load_bundle

    bundle = load_bundle(bundle_dir)
    feeds = decoder_inputs(bundle, 32)  # 32 frames of the demo motion
    ref = ort_session(bundle.file("decoder"), threads).run(None, feeds)[0]
    r = {}
    with tempfile.TemporaryDirectory() as tmp:
        q = os.path.join(tmp, "decoder_int8.onnx")
        nodes = quantize_int8(bundle.file("decoder"), q)
        h = os.path.join(tmp, "decoder_fp16.onnx")
        onnx.save(convert_float_to_float16(onnx.load(bundle.file("decoder")), keep_io_types=True), h)
        for name, f in (("int8", q), ("fp16", h)):
            r.update({f"{name}_{k}": v for k, v in _reduced_variant(bundle_dir, f, threads, seconds, fp32_fps, feeds, ref).items()})
        r["int8_nodes"] = len(nodes)
    flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
    r["cpu_isa"] = [f for f in ("avx512_vnni", "avx_vnni", "amx_int8", "avx512_bf16", "amx_bf16", "avx512_fp16") if f in flags]
    r["bf16_kernels"] = bf16_kernels()
    ok = [(r[f"{k}_fps_b32"], k) for k in ("int8", "fp16") if r[f"{k}_worth_it"]]
    r["reduced_precision_choice"] = max(ok)[1] if ok else "fp32"
    return r


def bench_torch(bundle_dir: str, batches, threads: int, seconds: float) -> dict:
    """The bundle's network in PyTorch eager (same configuration; weights do not change the cost)."""
    import torch

    from cape_addon.core.bundle import load_bundle

    from .export import body_hierarchy
    from .nn.model import CAPE, CapeConfig

    torch.set_num_threads(threads)
    bundle = load_bundle(bundle_dir, check_networks=False)
    model = CAPE(body_hierarchy(bundle.body), CapeConfig.from_dict(bundle.manifest["network"])).eval()
    out = {}
    with torch.no_grad():
        for B in batches:
            z, p, o = torch_condition(decoder_inputs(bundle, B))
            out[B] = _rate(lambda: model.decoder(z, p, o), B, seconds)
    return out


def gemm_rate(threads: int, n: int = 2048, seconds: float = 3.0) -> float:
    """float32 matrix-multiply rate of this machine (torch, ``threads`` threads), FLOP/s."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    return _rate(lambda: a @ b, 1, seconds) * 2 * n ** 3


def blender(what: str, frames: int = 250, timeout: int = 1800, bundle: str = "") -> dict:
    extra = ["--bundle", os.path.abspath(bundle)] if bundle else []
    p = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "bench_blender.py"), what, "--frames", str(frames)] + extra,
                       capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    for line in p.stdout.splitlines():
        if line.startswith("BENCH "):
            return json.loads(line[6:])
    raise RuntimeError(f"bench_blender {what} failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")


def main(argv=None) -> int:
    from cape_addon.core.bundle import load_bundle

    from .flops import count_flops

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0, help="per throughput figure")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results.json"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    ap.add_argument("--quick", action="store_true", help="shorter runs (bake 60 frames, cloth 12), for a smoke check")
    a = ap.parse_args(argv)
    bundle = load_bundle(a.bundle)
    T = a.threads
    r = {"bundle": bundle.name, "threads": T, "machine": {"processor": platform.processor() or platform.machine(),
                                                          "cores": os.cpu_count(), "python": platform.python_version()}}
    import tempfile

    tmp_holder = tempfile.TemporaryDirectory()
    tmp = tmp_holder.name
    print("decoder: the reference (the traced export of the same network) ...", flush=True)
    ref_dir, ref_model, ref_src = reference_bundle(bundle, os.path.join(tmp, "reference"))
    ref_file = os.path.join(ref_dir, bundle.manifest["decoder"])
    print("decoder: onnxruntime, the bundle's decoder and the reference side by side ...", flush=True)
    both = bench_side_by_side({"bundle": bundle.file("decoder"), "reference": ref_file}, (1, 32), T, 2 * a.seconds, a.bundle)
    ort_fps, ref_fps = both["bundle"], both["reference"]
    r["decoder_parity_mm"] = bundle.manifest.get("onnx", {}).get("decoder_parity_mm")
    r.update({"decoder_graph": bundle.manifest.get("onnx", {}).get("decoder_graph", "traced"), "reference_weights": ref_src,
              "decoder_fps_ort_ref_b1": ref_fps[1], "decoder_fps_ort_ref_b32": ref_fps[32],
              "speedup_vs_ref_b1": ort_fps[1] / ref_fps[1], "speedup_vs_ref_b32": ort_fps[32] / ref_fps[32]})
    if ref_src != "initialisation":  # the same weights: the two graphs must agree
        feeds = decoder_inputs(bundle, 8)
        a_ = ort_session(bundle.file("decoder"), T).run(None, feeds)[0]
        b_ = ort_session(ref_file, T).run(None, feeds)[0]
        r["reference_max_dev_mm"] = float(np.linalg.norm(a_ - b_, axis=-1).max() * 1000)
    print("decoder: single-frame latency by session settings ...", flush=True)
    r.update(single_frame_latency(bundle.file("decoder"), a.bundle))
    print("decoder: pytorch eager ...", flush=True)
    torch_fps = bench_torch(a.bundle, (1, 32), T, a.seconds)
    r.update({"decoder_fps_ort_b1": ort_fps[1], "decoder_fps_ort_b32": ort_fps[32],
              "decoder_fps_torch_b1": torch_fps[1], "decoder_fps_torch_b32": torch_fps[32]})
    print("decoder: reduced precision (int8, float16, bfloat16) ...", flush=True)
    r.update(bench_reduced(a.bundle, T, a.seconds, ort_fps))
    fl = count_flops(bundle.file("decoder"), 1)
    print("machine: GEMM rate and memory bandwidth ...", flush=True)
    rate = gemm_rate(T)
    bw = memory_bandwidth(T)
    mb = decoder_min_bytes(ref_model.decoder)
    F = fl["gemm_flops"]
    r.update({"decoder_gflop_per_frame": F / 1e9, "decoder_other_gop_per_frame": fl["other_flops"] / 1e9,
              "gemm_gflops": rate / 1e9, "roofline_fps": rate / F, "memory_bandwidth_gbs": bw / 1e9,
              "decoder_weight_bytes": mb["weight_bytes"], "decoder_activation_bytes_per_frame": mb["activation_bytes_per_frame"]})
    r["fraction_of_roofline_b32"] = r["decoder_fps_ort_b32"] / r["roofline_fps"]
    for B in (1, 32):
        r[f"decoder_bytes_per_frame_b{B}"] = mb["weight_bytes"] / B + mb["activation_bytes_per_frame"]
        r[f"roofline2_fps_b{B}"] = roofline2_fps(F, mb["weight_bytes"], mb["activation_bytes_per_frame"], rate, bw, B)
        r[f"fraction_of_roofline2_b{B}"] = ort_fps[B] / r[f"roofline2_fps_b{B}"]
        r[f"fraction_of_roofline2_ref_b{B}"] = ref_fps[B] / r[f"roofline2_fps_b{B}"]
    r["decoder_bytes_per_frame"] = r["decoder_bytes_per_frame_b1"]
    print("blender: live preview (the bundle, then the reference) ...", flush=True)
    r.update(blender("live", bundle=a.bundle))
    ref_live = blender("live", bundle=ref_dir)
    r.update({"live_update_ref_ms": ref_live["live_update_ms"], "live_update_ref_p90_ms": ref_live["live_update_p90_ms"],
              "live_handler_ref_ms": ref_live["live_handler_ms"]})
    frames = 60 if a.quick else 250
    print(f"blender: playback {frames} frames (cold, then cached) ...", flush=True)
    r.update(blender("playback", frames, bundle=a.bundle))
    print(f"blender: bake {frames} frames + Alembic ...", flush=True)
    r.update(blender("bake", frames))
    print("blender: cloth simulation ...", flush=True)
    r.update(blender("cloth", 12 if a.quick else 40))
    per_frame = r[f"bake{frames}_s"] / frames
    r["cape_s_per_frame"] = per_frame
    r["speedup_vs_cloth"] = r["cloth_s_per_frame"] / per_frame
    if a.quick:
        r["quick"] = True
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(r, fh, indent=2, sort_keys=True)
    write_doc(r, a.doc, frames)
    tmp_holder.cleanup()
    print(json.dumps(r, indent=2))
    return 0


def roofline_plot(r: dict, img: str) -> None:
    """The two-sided roofline of this machine with the decoder on it: attainable GFLOP/s
    against arithmetic intensity (FLOP per byte of memory traffic), the memory roof
    (bandwidth × intensity) and the GEMM roof; the decoder's minimum traffic at batch 1 and 32
    puts it at two intensities, its ceiling there on the roof, and the measured frames/s of the
    bundle's and the reference decoder below it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    F = r["decoder_gflop_per_frame"] * 1e9
    bw, peak = r["memory_bandwidth_gbs"], r["gemm_gflops"]
    ridge = peak / bw
    ai = {B: F / r[f"decoder_bytes_per_frame_b{B}"] for B in (1, 32)}
    x = np.logspace(np.log10(min(ai.values()) / 10), np.log10(max(ridge, max(ai.values())) * 10), 200)
    fig, ax = plt.subplots(figsize=(8.5, 6.2))
    ax.plot(x, np.minimum(bw * x, peak), color="#333", lw=2)
    ax.text(x[12], bw * x[12] * 1.25, f"memory roof: {bw:.1f} GB/s × intensity", rotation=33, fontsize=8, color="#333")
    ax.text(x[-60], peak * 1.12, f"GEMM roof: {peak:.0f} GFLOP/s", fontsize=8, color="#333")
    ax.axvline(ridge, color="#bbb", ls=":", lw=1)
    ax.text(ridge * 1.06, peak * 1.6, f"ridge point {ridge:.0f} FLOP/byte", color="#777", fontsize=8)
    colours = {1: "#c62", 32: "#26a"}
    lows = []
    for B in (1, 32):
        ceil = min(bw * ai[B], peak)
        ax.scatter([ai[B]], [ceil], marker="_", s=500, color=colours[B], lw=3, zorder=3,
                   label=f"batch {B}: ceiling {r[f'roofline2_fps_b{B}']:.0f} frames/s at {ai[B]:.1f} FLOP/byte")
        for key, mk, name in ((f"decoder_fps_ort_b{B}", "o", "bundle decoder"), (f"decoder_fps_ort_ref_b{B}", "x", "reference (traced) decoder")):
            if key in r:
                got = r[key] * F / 1e9
                lows.append(got)
                ax.scatter([ai[B]], [got], marker=mk, s=70, color=colours[B], zorder=4,
                           label=f"batch {B}, {name}: {r[key]:.1f} frames/s, {100 * got / ceil:.0f} % of the ceiling")
                ax.vlines(ai[B], got, ceil, color=colours[B], lw=0.8, ls="--", alpha=0.6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(min(lows + [peak]) / 3, peak * 3)
    ax.set_xlabel("arithmetic intensity: FLOP per byte of the minimum memory traffic")
    ax.set_ylabel("GFLOP/s (measured frames/s × FLOP per frame)")
    sides = {B: "memory" if ai[B] < ridge else "GEMM" for B in ai}
    bound = f"{sides[1]}-bound" if sides[1] == sides[32] else f"{sides[1]}-bound at batch 1, {sides[32]}-bound at batch 32"
    ax.set_title(f"two-sided roofline, {r['threads']} threads: at this machine's rates the decoder is {bound}", fontsize=10)
    ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1, frameon=False)
    ax.grid(True, which="both", alpha=0.25)
    fig.tight_layout()
    os.makedirs(os.path.dirname(img), exist_ok=True)
    fig.savefig(img, dpi=90)
    plt.close(fig)


def targets(r: dict) -> list[tuple[str, str, bool]]:
    """The speed targets (issue 13) against this run: (target, reached, met)."""
    ref = lambda k: f"; reference {r[k]:.1f}" if k in r else ""  # noqa: E731
    rows = [
        ("batch 1 ≥ 100 frames/s", f"{r['decoder_fps_ort_b1']:.1f} frames/s{ref('decoder_fps_ort_ref_b1')}", r["decoder_fps_ort_b1"] >= 100),
        ("batch 32 ≥ 150 frames/s", f"{r['decoder_fps_ort_b32']:.1f} frames/s{ref('decoder_fps_ort_ref_b32')}", r["decoder_fps_ort_b32"] >= 150),
        ("live update ≤ 25 ms median", f"{r['live_update_ms']:.1f} ms" + (f"; reference {r['live_update_ref_ms']:.1f} ms" if "live_update_ref_ms" in r else ""),
         r["live_update_ms"] <= 25),
        ("batched decoding ≥ 50 % of the two-sided roofline", f"{100 * r['fraction_of_roofline2_b32']:.0f} % at batch 32 "
         f"({100 * r['fraction_of_roofline2_b1']:.0f} % at batch 1; reference {100 * r['fraction_of_roofline2_ref_b32']:.0f} %)",
         r["fraction_of_roofline2_b32"] >= 0.5),
    ]
    if "playback_first_pass_fps" in r:
        rows += [
            ("playback first pass ≥ 24 frames/s (cold cache)", f"{r['playback_first_pass_fps']:.1f} frames/s",
             r["playback_first_pass_fps"] >= 24),
            ("a cached frame ≤ 5 ms (the handler)", f"{r['playback_cached_ms']:.1f} ms", r["playback_cached_ms"] <= 5),
            ("a random jump to a cached frame ≤ 5 ms", f"{r['scrub_cached_ms']:.1f} ms frame_set → key "
             f"(handler {r['scrub_cached_handler_ms']:.1f} ms)", r["scrub_cached_ms"] <= 5),
            ("an uncached frame no worse than 45 ms", f"{r['playback_cold_frame_ms']:.1f} ms", r["playback_cold_frame_ms"] <= 45),
        ]
    if r.get("decoder_parity_mm") is not None:
        rows.append(("≤ 0.05 mm from the PyTorch model on every vertex", f"{r['decoder_parity_mm']:.4f} mm (checked at export, "
                     "and by tests/test_onnx_decoder.py)", r["decoder_parity_mm"] <= 0.05))
    return rows


def timeline_plot(tl: dict, img: str) -> None:
    """The first playback pass: the frame Blender reached against time, and when the worker
    finished each batch of frames decoded ahead (docs/performance.md)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    t = tl["playhead_s"]
    ax.plot(t, range(1, len(t) + 1), color="#47a", lw=1.5, label="playhead (frame shown)")
    for k, (done, frames) in enumerate(tl["worker"]):
        ax.plot([done] * len(frames), frames, "|", color="#c84", ms=4, label="decoded ahead (batch done)" if k == 0 else None)
    ax.plot([0, t[-1]], [1, 1 + 24 * t[-1]], ":", color="#888", lw=1, label="24 frames/s")
    ax.set_xlabel("seconds from the first frame")
    ax.set_ylabel("frame")
    ax.set_title(f"decode-ahead against the playhead ({tl['ahead_frames']} frames ahead, batches of {tl['batch']}, "
                 f"{tl['threads']} worker threads)", fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    os.makedirs(os.path.dirname(img), exist_ok=True)
    fig.savefig(img, dpi=90)
    plt.close(fig)


def write_doc(r: dict, path: str, frames: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = os.path.join(os.path.dirname(path), "images", "performance.png")
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    names = ["ORT b1", "ORT b32", "ref b1", "ref b32", "torch b1", "torch b32", "roof b1", "roof b32"]
    vals = [r["decoder_fps_ort_b1"], r["decoder_fps_ort_b32"], r.get("decoder_fps_ort_ref_b1", 0), r.get("decoder_fps_ort_ref_b32", 0),
            r["decoder_fps_torch_b1"], r["decoder_fps_torch_b32"], r["roofline2_fps_b1"], r["roofline2_fps_b32"]]
    ax[0].bar(names, vals, color=["#4a7", "#4a7", "#9c9", "#9c9", "#47a", "#47a", "#aaa", "#aaa"])
    ax[0].set_ylabel("frames / s")
    ax[0].set_yscale("log")
    ax[0].tick_params(axis="x", labelsize=7)
    ax[0].set_title(f"decoder throughput ({r['threads']} threads, {r['bundle']})")
    parts = ["bake_pose_s", "bake_decode_s", "bake_keep_outside_s", "bake_write_s", "bake_export_s", "bake_other_s"]
    left = 0.0
    for p_, c in zip(parts, ["#c84", "#4a7", "#7c4", "#47a", "#a4a", "#aaa"]):
        ax[1].barh([0], [r[p_]], left=left, color=c, label=p_.replace("bake_", "").replace("_s", ""))
        left += r[p_]
    ax[1].barh([1], [r["cloth_s_per_frame"] * frames], color="#888", label="cloth simulation (same frames)")
    ax[1].set_yticks([0, 1], [f"CAPE bake {frames} frames", "Blender cloth"])
    ax[1].set_xscale("log")
    ax[1].set_xlabel("seconds")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(img), exist_ok=True)
    fig.savefig(img, dpi=90)
    plt.close(fig)
    roofline_plot(r, os.path.join(os.path.dirname(path), "images", "roofline.png"))
    if "playback_timeline" in r:
        timeline_plot(r["playback_timeline"], os.path.join(os.path.dirname(path), "images", "playback_timeline.png"))
    ref = lambda k, unit="frames/s": f" (reference {r[k]:.1f} {unit})" if k in r else ""  # noqa: E731
    W, A = r["decoder_weight_bytes"] / 1e6, r["decoder_activation_bytes_per_frame"] / 1e6
    bound = lambda B: "memory" if (r[f"decoder_bytes_per_frame_b{B}"] / (r["memory_bandwidth_gbs"] * 1e9)) > (  # noqa: E731
        r["decoder_gflop_per_frame"] / r["gemm_gflops"]) else "GEMM"
    rows = [
        ("Decoder, onnxruntime, batch 1", f"{r['decoder_fps_ort_b1']:.1f} frames/s{ref('decoder_fps_ort_ref_b1')}",
         f"{r['threads']} threads; {r['speedup_vs_ref_b1']:.2f}× the reference; graph: {r.get('decoder_graph', 'traced')}"),
        ("Decoder, onnxruntime, batch 32", f"{r['decoder_fps_ort_b32']:.1f} frames/s{ref('decoder_fps_ort_ref_b32')}",
         f"{r['threads']} threads; {r['speedup_vs_ref_b32']:.2f}× the reference"),
        ("Decoder, one frame after 10 ms idle", f"{r['single_frame_ms_t2_nospin']:.1f} ms not spinning",
         f"2 threads spinning {r['single_frame_ms_t2_spin']:.1f} ms, 1 thread {r['single_frame_ms_t1']:.1f} ms"),
        ("Decoder, PyTorch eager, batch 1", f"{r['decoder_fps_torch_b1']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder, PyTorch eager, batch 32", f"{r['decoder_fps_torch_b32']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder work per frame (matrix products)", f"{r['decoder_gflop_per_frame']:.3f} GFLOP", "from the ONNX graph's shapes"),
        ("Other work per frame (element-wise, reductions)", f"{r['decoder_other_gop_per_frame']:.3f} G ops", ""),
        ("Decoder minimum memory traffic per frame", f"{r['decoder_bytes_per_frame_b1'] / 1e6:.1f} MB at batch 1, "
         f"{r['decoder_bytes_per_frame_b32'] / 1e6:.1f} MB at batch 32", f"weights {W:.1f} MB once per call; every layer's output "
         f"written and read once, {A:.1f} MB per frame"),
        ("float32 matrix-multiply rate", f"{r['gemm_gflops']:.0f} GFLOP/s", f"torch, 2048², {r['threads']} threads"),
        ("Memory bandwidth", f"{r['memory_bandwidth_gbs']:.1f} GB/s", f"STREAM triad, torch, {r['threads']} threads, arrays far larger than the caches"),
        ("Two-sided roofline, batch 1 / 32", f"{r['roofline2_fps_b1']:.0f} / {r['roofline2_fps_b32']:.0f} frames/s",
         f"max(FLOPs / GEMM rate, bytes / bandwidth); {bound(1)}-bound / {bound(32)}-bound"),
        ("Reached, batch 1 / 32", f"{100 * r['fraction_of_roofline2_b1']:.0f} % / {100 * r['fraction_of_roofline2_b32']:.0f} %",
         f"reference {100 * r['fraction_of_roofline2_ref_b1']:.0f} % / {100 * r['fraction_of_roofline2_ref_b32']:.0f} %"),
        ("GEMM-only ceiling (rate / work), reached at batch 32", f"{r['roofline_fps']:.0f} frames/s, {100 * r['fraction_of_roofline_b32']:.1f} %",
         "the bound before 2026-12-16; out of reach for a memory-bound network"),
        ("Decoder, int8 per-vertex linears, batch 1 / 32", f"{r['int8_fps_b1']:.1f} / {r['int8_fps_b32']:.1f} frames/s",
         f"{r['int8_nodes']} layers quantised; max vertex deviation {r['int8_max_dev_mm']:.2f} mm; "
         f"{'faster and within 1 mm' if r['int8_worth_it'] else 'not faster, or too far from float32'}"),
        ("Decoder, float16, batch 1 / 32", f"{r['fp16_fps_b1']:.1f} / {r['fp16_fps_b32']:.1f} frames/s",
         f"max vertex deviation {r['fp16_max_dev_mm']:.2f} mm; "
         f"{'faster and within 1 mm' if r['fp16_worth_it'] else 'not faster, or too far from float32'}"),
        ("Decoder, bfloat16", "no kernels" if not any(r["bf16_kernels"].values()) else "partial",
         "onnxruntime CPU kernels in bfloat16: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in r["bf16_kernels"].items())),
        ("Reduced-precision path chosen", r["reduced_precision_choice"], f"ISA {', '.join(r['cpu_isa']) or 'none'}"),
        ("Live preview: frame_set → updated key (median of 100)", f"{r['live_update_ms']:.1f} ms{ref('live_update_ref_ms', 'ms')}",
         f"p90 {r['live_update_p90_ms']:.1f} ms; handler {r['live_handler_ms']:.1f} ms"),
        *([("Playback with the live preview, 1st pass (cold frame cache)", f"{r['playback_first_pass_fps']:.1f} frames/s",
            f"{r['playback_frames']} frames in order, decode-ahead on; an uncached frame's handler (decode-ahead off) "
            f"{r['playback_cold_frame_ms']:.1f} ms"),
           ("Playback, cached frames / random jumps", f"{r['playback_cached_ms']:.1f} / {r['scrub_cached_ms']:.1f} ms",
            f"handler median / frame_set → key median (its handler {r['scrub_cached_handler_ms']:.1f} ms); "
            f"cache {r['cache_mb_per_100_frames']:.1f} MB per 100 frames")] if "playback_first_pass_fps" in r else []),
        (f"Bake {frames} frames + Alembic", f"{r[f'bake{frames}_s']:.1f} s", f"pose {r['bake_pose_s']:.1f}, decode {r['bake_decode_s']:.1f}, keep outside {r['bake_keep_outside_s']:.1f}, keys {r['bake_write_s']:.1f}, export {r['bake_export_s']:.1f} s"),
        ("Bake: share of time decoding", f"{100 * r['bake_decode_fraction']:.0f} %", ""),
        ("Bake: peak memory", f"{r[f'bake{frames}_peak_mb']:.0f} MB", "peak resident memory of the Blender process, its own (VmHWM)"),
        ("Blender cloth, T-shirt on the same body and motion", f"{r['cloth_s_per_frame']:.2f} s/frame", f"{r['cloth_vertices']} vertices, quality {r['cloth_quality']}"),
        ("CAPE bake per frame vs cloth", f"{r['speedup_vs_cloth']:.0f}× faster", ""),
    ]
    text = ["# Performance", "", f"`make bench` on this machine ({r['machine']['cores']} cores, {r['machine']['processor']}), "
            f"bundle `{r['bundle']}`. Raw numbers: `bench/results.json`. *Reference*: the same network exported as "
            f"before 2026-12-16 (the traced graph, `capenet.export.export_decoder_traced`; weights: {r.get('reference_weights', '?')}), "
            "measured in turns with the bundle's decoder in the same run.", "", "| measure | value | notes |", "|---|---|---|"]
    text += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text += ["", "![performance](images/performance.png)", "", "![roofline](images/roofline.png)", "",
             *(["![playback timeline](images/playback_timeline.png)", ""] if "playback_timeline" in r else []),
             "Speed targets, this run:", "", "| target | reached | |", "|---|---|---|"]
    text += [f"| {a} | {b} | {'yes' if ok else '**no**'} |" for a, b, ok in targets(r)]
    text += [""]
    old = open(path).read() if os.path.isfile(path) else ""
    marker = "<!-- analysis -->"
    tail = old[old.index(marker):] if marker in old else marker + "\n"
    with open(path, "w") as fh:
        fh.write("\n".join(text) + "\n" + tail)


if __name__ == "__main__":
    sys.exit(main())
