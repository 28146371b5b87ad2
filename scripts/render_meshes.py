"""Render one or more meshes side by side to a PNG with Blender's Workbench engine.

Usage (bpy module or real Blender):
    python scripts/render_meshes.py IN.npz OUT.png [--size 1600x800] [--view front|side|three-quarter]
    blender -b -P scripts/render_meshes.py -- IN.npz OUT.png

IN.npz holds ``faces`` (F, 3) and ``vertices`` (K, V, 3) metres (Z up, facing −Y), optionally
``colors`` (K, 3) in 0..1 and ``labels`` (K,) strings drawn under each mesh. With
``faces_<k>``/``vertices_<k>`` keys instead, meshes of different topology can be mixed.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(description="render meshes side by side")
    ap.add_argument("inp")
    ap.add_argument("out")
    ap.add_argument("--size", default="1600x800")
    ap.add_argument("--view", default="front", choices=["front", "side", "three-quarter"])
    ap.add_argument("--gap", type=float, default=0.25, help="metres between meshes")
    return ap.parse_args(argv)


def _meshes(d):
    if "vertices" in d:
        V = d["vertices"]
        V = V[None] if V.ndim == 2 else V
        return [(V[k], d["faces"]) for k in range(len(V))]
    out = []
    k = 0
    while f"vertices_{k}" in d:
        out.append((d[f"vertices_{k}"], d[f"faces_{k}"]))
        k += 1
    return out


def main() -> int:
    import bpy
    from mathutils import Vector

    a = _args()
    d = dict(np.load(a.inp, allow_pickle=False))
    meshes = _meshes(d)
    colors = d.get("colors", np.tile([0.8, 0.75, 0.7], (len(meshes), 1)))
    labels = [str(s) for s in d.get("labels", [])]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    x = 0.0
    bbmin, bbmax = np.full(3, np.inf), np.full(3, -np.inf)
    for k, (V, F) in enumerate(meshes):
        V = np.asarray(V, dtype=np.float64)
        w = V[:, 0].max() - V[:, 0].min()
        offset = np.array([x - V[:, 0].min(), 0.0, 0.0])
        Vs = V + offset
        x += w + a.gap
        me = bpy.data.meshes.new(f"mesh{k}")
        me.from_pydata(Vs.tolist(), [], np.asarray(F).tolist())
        me.update()
        for p in me.polygons:
            p.use_smooth = True
        ob = bpy.data.objects.new(f"mesh{k}", me)
        scene.collection.objects.link(ob)
        mat = bpy.data.materials.new(f"mat{k}")
        mat.diffuse_color = (*[float(c) for c in colors[k]], 1.0)
        me.materials.append(mat)
        bbmin = np.minimum(bbmin, Vs.min(0))
        bbmax = np.maximum(bbmax, Vs.max(0))
        if k < len(labels) and labels[k]:
            cu = bpy.data.curves.new(f"label{k}", "FONT")
            cu.body = labels[k]
            cu.size = 0.07
            cu.align_x = "CENTER"
            t = bpy.data.objects.new(f"label{k}", cu)
            t.location = (float(Vs[:, 0].mean()), float(Vs[:, 1].min()) - 0.05, float(V[:, 2].min()) - 0.12)
            t.rotation_euler = (math.pi / 2, 0, 0)
            tm = bpy.data.materials.new(f"tmat{k}")
            tm.diffuse_color = (0.1, 0.1, 0.1, 1.0)
            cu.materials.append(tm)
            scene.collection.objects.link(t)
            bbmin[2] = min(bbmin[2], V[:, 2].min() - 0.16)
    center = (bbmin + bbmax) / 2
    ext = bbmax - bbmin
    W, H = (int(s) for s in a.size.split("x"))
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = float(max(ext[0], ext[2] * W / H) * 1.08)
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    dirs = {"front": (0.0, -1.0, 0.0), "side": (1.0, 0.0, 0.0), "three-quarter": (0.7, -0.7, 0.15)}
    dv = Vector(dirs[a.view]).normalized()
    cam.location = Vector(center.tolist()) + dv * 10.0
    cam.rotation_euler = (-dv).to_track_quat("-Z", "Y").to_euler()
    if a.view == "side":
        cam_data.ortho_scale = float(max(ext[1] + 0.3, ext[2] * W / H) * 1.08)
    scene.camera = cam
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "MATERIAL"
    scene.display.shading.show_cavity = True
    scene.display.shading.cavity_type = "WORLD"
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.world = bpy.data.worlds.new("w")
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = a.out
    bpy.ops.render.render(write_still=True)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
