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

from .bench_report import write_doc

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


#: the fit's benchmark: a body far from the default (anny's heavy woman) remeshed to this many
#: vertices, fitted with both registration steps (the issue's bound: 10 s on this machine)
FIT_BENCH = {"phenotype": {"gender": 1.0, "weight": 1.0, "muscle": 0.0}, "vertices": 20000, "runs": 2}


def bench_fit(bundle) -> dict:
    """Seconds to fit the bundle body to a 20,000-vertex mesh of another shape and topology
    (the best of ``runs``), and what the fit left: the clothed share and median distance of the
    torso. Needs anny (the target is one of its phenotypes)."""
    from cape_addon.core.body import SMPL_JOINT_NAMES
    from cape_addon.core.fit import fit_correspondence

    from .body.anny_body import build_default_body
    from .body.standins import remesh

    target = remesh(build_default_body(FIT_BENCH["phenotype"]), FIT_BENCH["vertices"])
    joints = {n: target.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
    times = []
    for _ in range(FIT_BENCH["runs"]):
        t = time.perf_counter()
        fit = fit_correspondence(bundle.body, bundle.body.topology_hash, target.vertices, target.faces, joints,
                                 target.weights, list(SMPL_JOINT_NAMES))
        times.append(time.perf_counter() - t)
    torso = fit.info["regions"]["torso"]
    return {"fit_s": min(times), "fit_vertices": int(target.n_vertices),
            "fit_torso_dressed": 1 - torso["bare"] / torso["vertices"], "fit_torso_residual_mm": torso["residual_mm"]}


def measure_decoder(bundle, bundle_dir: str, T: int, seconds: float, tmp: str) -> tuple[dict, str]:
    """The decoder alone: onnxruntime against the reference export side by side, single-frame
    latency, PyTorch eager, reduced precision, and the machine's roofline. Returns the figures
    and the reference bundle's folder (the live-preview figure measures it too)."""
    from .flops import count_flops

    print("decoder: the reference (the traced export of the same network) ...", flush=True)
    ref_dir, ref_model, ref_src = reference_bundle(bundle, os.path.join(tmp, "reference"))
    ref_file = os.path.join(ref_dir, bundle.manifest["decoder"])
    print("decoder: onnxruntime, the bundle's decoder and the reference side by side ...", flush=True)
    both = bench_side_by_side({"bundle": bundle.file("decoder"), "reference": ref_file}, (1, 32), T, 2 * seconds, bundle_dir)
    ort_fps, ref_fps = both["bundle"], both["reference"]
    r = {"decoder_parity_mm": bundle.manifest.get("onnx", {}).get("decoder_parity_mm"),
         "decoder_graph": bundle.manifest.get("onnx", {}).get("decoder_graph", "traced"), "reference_weights": ref_src,
         "decoder_fps_ort_ref_b1": ref_fps[1], "decoder_fps_ort_ref_b32": ref_fps[32],
         "speedup_vs_ref_b1": ort_fps[1] / ref_fps[1], "speedup_vs_ref_b32": ort_fps[32] / ref_fps[32]}
    if ref_src != "initialisation":  # the same weights: the two graphs must agree
        feeds = decoder_inputs(bundle, 8)
        a_ = ort_session(bundle.file("decoder"), T).run(None, feeds)[0]
        b_ = ort_session(ref_file, T).run(None, feeds)[0]
        r["reference_max_dev_mm"] = float(np.linalg.norm(a_ - b_, axis=-1).max() * 1000)
    print("decoder: single-frame latency by session settings ...", flush=True)
    r.update(single_frame_latency(bundle.file("decoder"), bundle_dir))
    print("decoder: pytorch eager ...", flush=True)
    torch_fps = bench_torch(bundle_dir, (1, 32), T, seconds)
    r.update({"decoder_fps_ort_b1": ort_fps[1], "decoder_fps_ort_b32": ort_fps[32],
              "decoder_fps_torch_b1": torch_fps[1], "decoder_fps_torch_b32": torch_fps[32]})
    print("decoder: reduced precision (int8, float16, bfloat16) ...", flush=True)
    r.update(bench_reduced(bundle_dir, T, seconds, ort_fps))
    fl = count_flops(bundle.file("decoder"), 1)
    print("machine: GEMM rate and memory bandwidth ...", flush=True)
    rate, bw, mb = gemm_rate(T), memory_bandwidth(T), decoder_min_bytes(ref_model.decoder)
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
    return r, ref_dir


def measure_blender(bundle_dir: str, ref_dir: str, frames: int, cloth_frames: int) -> dict:
    """Inside Blender: the live preview (the bundle, then the reference), playback, the bake
    with its Alembic, and Blender's cloth simulation of the same motion."""
    print("blender: live preview (the bundle, then the reference) ...", flush=True)
    r = blender("live", bundle=bundle_dir)
    ref_live = blender("live", bundle=ref_dir)
    r.update({"live_update_ref_ms": ref_live["live_update_ms"], "live_update_ref_p90_ms": ref_live["live_update_p90_ms"],
              "live_handler_ref_ms": ref_live["live_handler_ms"]})
    print(f"blender: playback {frames} frames (cold, then cached) ...", flush=True)
    r.update(blender("playback", frames, bundle=bundle_dir))
    print(f"blender: bake {frames} frames + Alembic ...", flush=True)
    r.update(blender("bake", frames))
    print("blender: cloth simulation ...", flush=True)
    r.update(blender("cloth", cloth_frames))
    return r


def _save(r: dict, out: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(r, fh, indent=2, sort_keys=True)


def main(argv=None) -> int:
    import tempfile

    from cape_addon.core.bundle import load_bundle

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0, help="per throughput figure")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results.json"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    ap.add_argument("--quick", action="store_true", help="shorter runs (bake 60 frames, cloth 12), for a smoke check")
    ap.add_argument("--only", choices=["fit"], help="measure this part alone, into the existing results, and rewrite the doc")
    a = ap.parse_args(argv)
    bundle = load_bundle(a.bundle)
    if a.only == "fit":
        with open(a.out) as fh:
            r = json.load(fh)
        r.update(bench_fit(bundle))
        _save(r, a.out)
        from . import bench_report

        return bench_report.main(["--results", a.out, "--doc", a.doc])
    r = {"bundle": bundle.name, "threads": a.threads, "machine": {"processor": platform.processor() or platform.machine(),
                                                                 "cores": os.cpu_count(), "python": platform.python_version()}}
    frames = 60 if a.quick else 250
    with tempfile.TemporaryDirectory() as tmp:
        decoder, ref_dir = measure_decoder(bundle, a.bundle, a.threads, a.seconds, tmp)
        r.update(decoder)
        r.update(measure_blender(a.bundle, ref_dir, frames, 12 if a.quick else 40))
    print("fit: a 20,000-vertex body of another shape ...", flush=True)
    r.update(bench_fit(bundle))
    r["cape_s_per_frame"] = r[f"bake{frames}_s"] / frames
    r["speedup_vs_cloth"] = r["cloth_s_per_frame"] / r["cape_s_per_frame"]
    if a.quick:
        r["quick"] = True
    _save(r, a.out)
    write_doc(r, a.doc, frames)  # capenet.bench_report: re-render with `python -m capenet.bench_report`
    print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
