"""Blender-side benchmarks (run by ``capenet.bench`` in a bpy subprocess; prints one JSON line).

    python scripts/bench_blender.py live|bake|cloth|playback [--frames N] [--bundle DIR]

live:  median time from ``scene.frame_set`` to the updated preview shape key on the default
       body (100 frame changes to frames not decoded yet, live preview on, decode-ahead off).
bake:  a bake of N frames of the demo motion to shape keys plus an Alembic export, wall time
       split into pose extraction, decoding, shape-key writing and export; peak memory.
playback: the timeline played with the live preview on: a first pass of N frames from a cold
       frame cache (decode-ahead on; its timeline), a second (cached) pass, 100 random jumps to
       cached frames, 40 uncached frames with decode-ahead off, the cache's size.
cloth: Blender's own cloth simulation of a T-shirt cut from the same body, colliding with the
       body, over the same motion: seconds per frame.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cape_cli import addon_module, ensure_addon, op  # noqa: E402


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB) since it started its program. Linux: VmHWM of
    /proc/self/status. Not ru_maxrss there: it keeps the high-water mark of the process image
    before exec, which for a child started with vfork (Python's subprocess) is the parent's peak
    (make bench's own bandwidth arrays, 4 GB, were reported as the bake's)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2 ** 20 if sys.platform == "darwin" else rss / 1024  # bytes on macOS, KiB elsewhere


def demo_scene(bpy, frames: int, bundle: str = ""):
    return addon_module(bpy, "blender.io.body").demo_scene(bpy.context, frames, bundle)


def timed_handler(bpy):
    """Time the live preview's frame handler: (the preview module, its own refresh_preview to put
    back, the list each call's seconds are appended to)."""
    preview = addon_module(bpy, "blender.preview.preview")  # where the frame handler finds refresh_preview
    orig = preview.refresh_preview
    handler_t: list[float] = []

    def timed(o, depsgraph=None):
        t = time.perf_counter()
        orig(o, depsgraph)
        handler_t.append(time.perf_counter() - t)

    preview.refresh_preview = timed
    return preview, orig, handler_t


def bench_live(bpy, n: int = 100, bundle_dir: str = "") -> dict:
    obj, arm, bundle = demo_scene(bpy, 120, bundle_dir)
    addon_module(bpy, "blender.preview.ahead").ENABLED = False  # each frame decoded when reached (playback measures decode-ahead)
    op(bpy.ops.cape.dress)
    scn = bpy.context.scene
    kb = obj.data.shape_keys.key_blocks["CAPE_preview"]
    preview, orig, handler_t = timed_handler(bpy)
    times = []
    pts = addon_module(bpy, "blender.io.compat").key_points(kb)  # the fast read, as the add-on reads keys
    co = np.empty(len(pts) * 3, np.float32)
    for i in range(n + 5):
        f = 2 + (i * 7) % 110
        pts.foreach_get("co", co)
        before = co.copy()
        t = time.perf_counter()
        scn.frame_set(f)
        pts.foreach_get("co", co)  # the updated key is readable here
        dt = time.perf_counter() - t
        assert not np.array_equal(before, co), "preview did not change"
        if i >= 5:
            times.append(dt)
    preview.refresh_preview = orig
    return {"live_update_ms": 1000 * statistics.median(times), "live_update_p90_ms": 1000 * float(np.percentile(times, 90)),
            "live_handler_ms": 1000 * statistics.median(handler_t[5:]), "frame_changes": n, "bundle": bundle.name}


def bench_playback(bpy, frames: int = 250, bundle_dir: str = "") -> dict:
    """Playing the timeline with the live preview on: a first pass over ``frames`` frames from a
    cold frame cache with decode-ahead (frames/s as Blender reaches them, and its timeline), a
    second pass (the handler's median for a cached frame), random jumps to cached frames, 40
    uncached frames with decode-ahead off (the handler's median), and the cache's size."""
    import random

    obj, arm, bundle = demo_scene(bpy, frames, bundle_dir)
    ahead = addon_module(bpy, "blender.preview.ahead")
    op(bpy.ops.cape.dress)
    scn = bpy.context.scene
    cache = addon_module(bpy, "blender.io.state").frame_cache()
    ahead.drop()
    cache.clear()
    del ahead.TIMELINE[:]
    preview, orig, handler_t = timed_handler(bpy)
    try:
        t0 = time.perf_counter()
        playhead = []
        for f in range(1, frames + 1):
            scn.frame_set(f)
            playhead.append(time.perf_counter() - t0)
        first = time.perf_counter() - t0
        worker = [(t - t0, fr) for t, fr in ahead.TIMELINE if t >= t0]
        handler_t.clear()
        for f in range(1, frames + 1):
            scn.frame_set(f)
        cached = list(handler_t)
        rng = random.Random(0)
        jumps = []
        handler_t.clear()
        for _ in range(100):
            f = rng.randint(1, frames)
            t = time.perf_counter()
            scn.frame_set(f)
            jumps.append(time.perf_counter() - t)
        jump_handler = list(handler_t)
        # one uncached frame decoded when the playhead reaches it (decode-ahead off): the handler
        ahead.ENABLED = False
        ahead.drop()
        cache.clear()
        handler_t.clear()
        for f in range(2, 2 + 40):
            scn.frame_set(f)
        cold = list(handler_t)
    finally:
        ahead.ENABLED = True
        preview.refresh_preview = orig
    return {"playback_first_pass_fps": frames / first, "playback_cold_frame_ms": 1000 * statistics.median(cold),
            "playback_cached_ms": 1000 * statistics.median(cached), "scrub_cached_ms": 1000 * statistics.median(jumps),
            "scrub_cached_handler_ms": 1000 * statistics.median(jump_handler),
            "cache_mb_per_100_frames": cache.nbytes / max(len(cache), 1) * 100 / 2 ** 20, "playback_frames": frames,
            "playback_bundle": bundle.name, "playback_motion": bundle.motion is not None,
            "playback_timeline": {"playhead_s": [round(t, 4) for t in playhead],
                                  "worker": [[round(t, 4), [int(f) for f in fr]] for t, fr in worker],
                                  "ahead_frames": ahead.AHEAD_FRAMES, "batch": ahead.BATCH, "threads": ahead.THREADS}}


def bench_bake(bpy, frames: int) -> dict:
    obj, arm, bundle = demo_scene(bpy, frames)
    baking, export = addon_module(bpy, "blender.bake.bake"), addon_module(bpy, "blender.bake.export")
    t0 = time.perf_counter()
    job = baking.BakeJob(bpy.context, obj, 1, frames)
    timings = job.run()
    t_bake = time.perf_counter() - t0
    path = os.path.join(tempfile.mkdtemp(), "bench.abc")
    t1 = time.perf_counter()
    export.export_alembic(bpy.context, obj, path)
    t_abc = time.perf_counter() - t1
    total = t_bake + t_abc
    peak_mb = peak_rss_mb()
    return {f"bake{frames}_s": total, "bake_pose_s": timings["pose"], "bake_decode_s": timings["decode"],
            "bake_keep_outside_s": timings["keep_outside"], "bake_write_s": timings["write"], "bake_export_s": t_abc,
            "bake_other_s": total - sum(timings.values()) - t_abc, f"bake{frames}_peak_mb": peak_mb,
            "bake_decode_fraction": timings["decode"] / total, "abc_mb": os.path.getsize(path) / 1e6,
            "bundle": bundle.name}


def bench_cloth(bpy, frames: int) -> dict:
    """A T-shirt cut from the body (torso and upper arms, pushed out 1.5 cm), Cotton-like
    settings, the body as collider, simulated over the demo motion."""
    obj, arm, bundle = demo_scene(bpy, frames)
    body = bundle.body
    V, Fc = body.vertices, body.faces
    W = body.weights
    J = {n: i for i, n in enumerate(body.joint_names)}
    torso = W[:, [J[n] for n in ("Pelvis", "Spine1", "Spine2", "Spine3", "L_Collar", "R_Collar", "L_Shoulder", "R_Shoulder")]].sum(1)
    keep_v = (torso > 0.5) & (V[:, 2] > 0.80) & (V[:, 2] < 1.42)
    faces = Fc[keep_v[Fc].all(1)]
    idx = np.unique(faces)
    remap = -np.ones(len(V), int)
    remap[idx] = np.arange(len(idx))
    n = body.normals
    sv = V[idx] + 0.015 * n[idx]
    me = bpy.data.meshes.new("shirt")
    me.from_pydata(sv.tolist(), [], remap[faces].tolist())
    shirt = bpy.data.objects.new("Shirt", me)
    bpy.context.scene.collection.objects.link(shirt)
    shirt.parent = arm
    for name in body.joint_names:
        shirt.vertex_groups.new(name=name)
    pin = shirt.vertex_groups.new(name="pin")
    top = sv[:, 2] > 1.38  # the collar is pinned to the body
    pin.add([int(i) for i in np.flatnonzero(top)], 1.0, "REPLACE")
    for j, name in enumerate(body.joint_names):
        w = W[idx, j]
        vg = shirt.vertex_groups[name]
        for i in np.flatnonzero(w > 1e-4):
            vg.add([int(i)], float(w[i]), "REPLACE")
    m = shirt.modifiers.new("Armature", "ARMATURE")
    m.object = arm
    cl = shirt.modifiers.new("Cloth", "CLOTH")
    s = cl.settings
    s.quality = 5
    s.mass = 0.3
    s.tension_stiffness = s.compression_stiffness = 15
    s.shear_stiffness = 15
    s.bending_stiffness = 0.5
    s.vertex_group_mass = "pin"
    cl.collision_settings.use_self_collision = False
    cl.point_cache.frame_start, cl.point_cache.frame_end = 1, frames
    coll = obj.modifiers.new("Collision", "COLLISION")
    del coll
    scn = bpy.context.scene
    times = []
    for f in range(1, frames + 1):
        t = time.perf_counter()
        scn.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        shirt.evaluated_get(dg)
        times.append(time.perf_counter() - t)
    return {"cloth_s_per_frame": statistics.median(times[1:]), "cloth_vertices": int(len(sv)), "cloth_frames": frames,
            "cloth_quality": 5}


def main():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["live", "bake", "cloth", "playback"])
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--bundle", default="", help="live: this bundle folder instead of the default one")
    a = ap.parse_args(argv)
    import bpy

    ensure_addon()
    if a.what == "live":
        r = bench_live(bpy, bundle_dir=a.bundle)
    elif a.what == "bake":
        r = bench_bake(bpy, a.frames)
    elif a.what == "playback":
        r = bench_playback(bpy, a.frames, a.bundle)
    else:
        r = bench_cloth(bpy, a.frames)
    print("BENCH " + json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
