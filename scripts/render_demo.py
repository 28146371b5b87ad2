"""Render the demo picture: a few frames of a baked scene side by side, undressed and in two
outfit types, the garments coloured by the materials Dress gives them (skin, top, bottom).

    python scripts/render_demo.py --blend out/demo.blend --out out/demo.png [--frames 12,40,70,100]
        [--outfits shortshort,longlong] [--object "CAPE Body"]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cape_cli import Fail, addon_module, ensure_addon, op, run_main, script_log  # noqa: E402

log = script_log("render_demo")


def main(argv) -> int:
    ap = argparse.ArgumentParser(prog="render_demo.py")
    ap.add_argument("--blend", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--object", default="CAPE Body")
    ap.add_argument("--frames", default="12,40,70,100")
    ap.add_argument("--outfits", default="shortshort,longlong")
    ap.add_argument("--size", default="1800x1900")
    a = ap.parse_args(argv)
    import bpy

    if not os.path.isfile(a.blend):
        raise Fail(f"no such file {a.blend}")
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(a.blend))
    ensure_addon()
    obj = bpy.data.objects.get(a.object)
    if obj is None:
        raise Fail(f"no object {a.object!r} in {a.blend}")
    evaluated = addon_module(bpy, "blender.io.scene").evaluated_world
    frames = [int(f) for f in a.frames.split(",")]
    outfits = a.outfits.split(",")
    scn = bpy.context.scene
    bpy.context.view_layer.objects.active = obj
    faces = np.array([p.vertices[:] for p in obj.data.polygons])
    keys = obj.data.shape_keys
    materials = addon_module(bpy, "blender.io.materials")
    skin = np.array(materials.COLOURS[materials.SKIN][:3])
    rows = {"undressed": [], **{o: [] for o in outfits}}
    tint = {"undressed": np.tile(skin, (len(obj.data.vertices), 1))}
    for f in frames:  # undressed: the CAPE keys muted
        for kb in keys.key_blocks[1:]:
            kb.mute = True
        scn.frame_set(f)
        rows["undressed"].append(evaluated(obj))
    for kb in keys.key_blocks[1:]:
        kb.mute = False
    for outfit in outfits:  # each outfit through the live preview, same seed; coloured by its garment materials
        obj.cape.outfit = outfit
        op(bpy.ops.cape.dress)
        tint[outfit] = garment_tint(obj, materials)
        for f in frames:
            scn.frame_set(f)
            rows[outfit].append(evaluated(obj))
        obj.cape.live = False
    seed = obj.cape.seed
    bundle = addon_module(bpy, "blender.io.state").bundle_for(obj)
    meshes, colors, labels, vcols = [], [], [], []
    for name, verts in rows.items():
        for f, V in zip(frames, verts):
            meshes.append((V, faces))
            colors.append(tuple(skin))
            vcols.append(tint[name])
            labels.append(f"frame {f} · {name}" + ("" if name == "undressed" else f" (seed {seed})"))
    render = addon_free_render()
    W, H = (int(s) for s in a.size.split("x"))
    render(meshes, os.path.abspath(a.out), colors, labels, (W, H), "front", 0.3, len(rows), vertex_colors=vcols)
    log.info(f"{bundle.name}{'' if bundle.trained else ' (UNTRAINED placeholder)'}: wrote {a.out}")
    return 0


def garment_tint(obj, materials) -> np.ndarray:
    """(V, 3) vertex colours of the object's garment materials (its CAPE_top / CAPE_bottom groups)."""
    V = len(obj.data.vertices)
    out = np.tile(np.array(materials.COLOURS[materials.SKIN][:3]), (V, 1))
    for name in (materials.TOP, materials.BOTTOM):
        gi = obj.vertex_groups[name].index
        w = np.zeros(V)
        for v in obj.data.vertices:
            for g in v.groups:
                if g.group == gi:
                    w[v.index] = g.weight
        out[w >= 0.5] = materials.COLOURS[name][:3]
    return out


def addon_free_render():
    from render_meshes import render

    return render


if __name__ == "__main__":
    run_main(main, "render_demo")
