"""The page and pictures of ``make bench``, written from its measurements alone:
``docs/performance.md``, ``docs/images/performance.png``, ``roofline.png`` and
``playback_timeline.png`` from ``bench/results.json`` (what :mod:`capenet.bench` measures and
writes), so the docs can be re-rendered without measuring again:

    python -m capenet.bench_report [--results bench/results.json] [--doc docs/performance.md]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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
    if "fit_s" in r:
        rows.append(("fitting a 20,000-vertex body of another shape ≤ 10 s", f"{r['fit_s']:.1f} s ({r['fit_vertices']:,} vertices; "
                     f"torso {100 * r['fit_torso_dressed']:.0f} % dressed, {r['fit_torso_residual_mm']:.1f} mm left)", r["fit_s"] <= 10))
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


def performance_plot(r: dict, img: str, frames: int) -> None:
    """The decoder's throughput bars and the bake's time by phase against Blender's cloth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(img, dpi=90)
    plt.close(fig)


def measure_rows(r: dict, frames: int) -> list[tuple[str, str, str]]:
    """The page's table: (measure, value, notes) per figure of the run."""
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
        *([("Fit to a mesh of another shape and topology", f"{r['fit_s']:.1f} s", f"anny's heavy woman remeshed to "
            f"{r['fit_vertices']:,} vertices: skeleton, shape space, smooth ICP, correspondence (core.fit)")] if "fit_s" in r else []),
    ]
    return rows


def write_doc(r: dict, path: str, frames: int) -> None:
    """docs/performance.md and its pictures from the run's figures ``r``; the hand-written
    analysis below the page's ``<!-- analysis -->`` marker is kept."""
    images = os.path.join(os.path.dirname(path), "images")
    os.makedirs(images, exist_ok=True)
    performance_plot(r, os.path.join(images, "performance.png"), frames)
    roofline_plot(r, os.path.join(images, "roofline.png"))
    if "playback_timeline" in r:
        timeline_plot(r["playback_timeline"], os.path.join(images, "playback_timeline.png"))
    rows = measure_rows(r, frames)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=os.path.join(ROOT, "bench", "results.json"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    a = ap.parse_args(argv)
    with open(a.results) as fh:
        r = json.load(fh)
    frames = next(int(k[4:-2]) for k in r if k.startswith("bake") and k.endswith("_s") and k[4:-2].isdigit())
    write_doc(r, a.doc, frames)
    print(f"wrote {a.doc} from {a.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
