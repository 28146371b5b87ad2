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


def decoder_inputs(bundle, B: int, seed: int = 0):
    from cape_addon.core.body import pose_features
    from cape_addon.core.motion import demo_motion
    from cape_addon.core.runtime import outfit_one_hot, sample_z

    poses, _ = demo_motion(max(B, 8), 24)
    feats = pose_features(bundle.body.smpl_pose_to_rotmats(poses[:B]))
    z = np.repeat(sample_z(seed, bundle.latent_size)[None], B, 0)
    return z, feats, outfit_one_hot(bundle, 0, B)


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
        z, p, o = decoder_inputs(bundle, B)
        feeds = {"z": z, "pose": p, "outfit": o}
        out[B] = _rate(lambda: sess.run(["offsets"], feeds), B, seconds)
    return out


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
    z, p, o = decoder_inputs(bundle, 32)  # 32 frames of the demo motion
    feeds = {"z": z, "pose": p, "outfit": o}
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
            z, p, o = (torch.from_numpy(a) for a in decoder_inputs(bundle, B))
            out[B] = _rate(lambda: model.decoder(z, p, o), B, seconds)
    return out


def gemm_rate(threads: int, n: int = 2048, seconds: float = 3.0) -> float:
    """float32 matrix-multiply rate of this machine (torch, ``threads`` threads), FLOP/s."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    return _rate(lambda: a @ b, 1, seconds) * 2 * n ** 3


def blender(what: str, frames: int = 250, timeout: int = 1800) -> dict:
    p = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "bench_blender.py"), what, "--frames", str(frames)],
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
    print("decoder: onnxruntime ...", flush=True)
    ort_fps = bench_ort(a.bundle, (1, 32), T, a.seconds)
    print("decoder: pytorch eager ...", flush=True)
    torch_fps = bench_torch(a.bundle, (1, 32), T, a.seconds)
    r.update({"decoder_fps_ort_b1": ort_fps[1], "decoder_fps_ort_b32": ort_fps[32],
              "decoder_fps_torch_b1": torch_fps[1], "decoder_fps_torch_b32": torch_fps[32]})
    print("decoder: reduced precision (int8, float16, bfloat16) ...", flush=True)
    r.update(bench_reduced(a.bundle, T, a.seconds, ort_fps))
    fl = count_flops(bundle.file("decoder"), 1)
    rate = gemm_rate(T)
    r.update({"decoder_gflop_per_frame": fl["gemm_flops"] / 1e9, "decoder_other_gop_per_frame": fl["other_flops"] / 1e9,
              "gemm_gflops": rate / 1e9, "roofline_fps": rate / fl["gemm_flops"]})
    r["fraction_of_roofline_b32"] = r["decoder_fps_ort_b32"] / r["roofline_fps"]
    print("blender: live preview ...", flush=True)
    r.update(blender("live"))
    frames = 60 if a.quick else 250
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
    print(json.dumps(r, indent=2))
    return 0


def write_doc(r: dict, path: str, frames: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = os.path.join(os.path.dirname(path), "images", "performance.png")
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    names = ["ORT b1", "ORT b32", "torch b1", "torch b32", "ceiling"]
    vals = [r["decoder_fps_ort_b1"], r["decoder_fps_ort_b32"], r["decoder_fps_torch_b1"], r["decoder_fps_torch_b32"], r["roofline_fps"]]
    ax[0].bar(names, vals, color=["#4a7", "#4a7", "#47a", "#47a", "#aaa"])
    ax[0].set_ylabel("frames / s")
    ax[0].set_yscale("log")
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
    rows = [
        ("Decoder, onnxruntime, batch 1", f"{r['decoder_fps_ort_b1']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder, onnxruntime, batch 32", f"{r['decoder_fps_ort_b32']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder, PyTorch eager, batch 1", f"{r['decoder_fps_torch_b1']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder, PyTorch eager, batch 32", f"{r['decoder_fps_torch_b32']:.1f} frames/s", f"{r['threads']} threads"),
        ("Decoder work per frame (matrix products)", f"{r['decoder_gflop_per_frame']:.3f} GFLOP", "from the ONNX graph's shapes"),
        ("Other work per frame (element-wise, reductions)", f"{r['decoder_other_gop_per_frame']:.3f} G ops", ""),
        ("float32 matrix-multiply rate", f"{r['gemm_gflops']:.0f} GFLOP/s", f"torch, 2048², {r['threads']} threads"),
        ("Ceiling (rate / work)", f"{r['roofline_fps']:.0f} frames/s", ""),
        ("Reached at batch 32", f"{100 * r['fraction_of_roofline_b32']:.1f} %", ""),
        ("Decoder, int8 per-vertex linears, batch 1 / 32", f"{r['int8_fps_b1']:.1f} / {r['int8_fps_b32']:.1f} frames/s",
         f"{r['int8_nodes']} layers quantised; max vertex deviation {r['int8_max_dev_mm']:.2f} mm; "
         f"{'faster and within 1 mm' if r['int8_worth_it'] else 'not faster, or too far from float32'}"),
        ("Decoder, float16, batch 1 / 32", f"{r['fp16_fps_b1']:.1f} / {r['fp16_fps_b32']:.1f} frames/s",
         f"max vertex deviation {r['fp16_max_dev_mm']:.2f} mm; "
         f"{'faster and within 1 mm' if r['fp16_worth_it'] else 'not faster, or too far from float32'}"),
        ("Decoder, bfloat16", "no kernels" if not any(r["bf16_kernels"].values()) else "partial",
         "onnxruntime CPU kernels in bfloat16: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in r["bf16_kernels"].items())),
        ("Reduced-precision path chosen", r["reduced_precision_choice"], f"ISA {', '.join(r['cpu_isa']) or 'none'}"),
        ("Live preview: frame_set → updated key (median of 100)", f"{r['live_update_ms']:.1f} ms", f"p90 {r['live_update_p90_ms']:.1f} ms; handler {r['live_handler_ms']:.1f} ms"),
        (f"Bake {frames} frames + Alembic", f"{r[f'bake{frames}_s']:.1f} s", f"pose {r['bake_pose_s']:.1f}, decode {r['bake_decode_s']:.1f}, keep outside {r['bake_keep_outside_s']:.1f}, keys {r['bake_write_s']:.1f}, export {r['bake_export_s']:.1f} s"),
        ("Bake: share of time decoding", f"{100 * r['bake_decode_fraction']:.0f} %", ""),
        ("Bake: peak memory", f"{r[f'bake{frames}_peak_mb']:.0f} MB", "max RSS of the Blender process"),
        ("Blender cloth, T-shirt on the same body and motion", f"{r['cloth_s_per_frame']:.2f} s/frame", f"{r['cloth_vertices']} vertices, quality {r['cloth_quality']}"),
        ("CAPE bake per frame vs cloth", f"{r['speedup_vs_cloth']:.0f}× faster", ""),
    ]
    text = ["# Performance", "", f"`make bench` on this machine ({r['machine']['cores']} cores, {r['machine']['processor']}), "
            f"bundle `{r['bundle']}`. Raw numbers: `bench/results.json`.", "", "| measure | value | notes |", "|---|---|---|"]
    text += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text += ["", "![performance](images/performance.png)", ""]
    old = open(path).read() if os.path.isfile(path) else ""
    marker = "<!-- analysis -->"
    tail = old[old.index(marker):] if marker in old else marker + "\n"
    with open(path, "w") as fh:
        fh.write("\n".join(text) + "\n" + tail)


if __name__ == "__main__":
    sys.exit(main())
