"""Render meshes side by side (optionally in rows) to a PNG with Blender's Workbench engine.

Usage (bpy module or real Blender):
    python scripts/render_meshes.py IN.npz OUT.png [--size 1600x800] [--view front|side|three-quarter] [--rows N]
    blender -b -P scripts/render_meshes.py -- IN.npz OUT.png

IN.npz holds ``faces`` (F, 3) and ``vertices`` (K, V, 3) metres (Z up, facing −Y), optionally
``colors`` (K, 3) in 0..1, ``vertex_colors`` (K, V, 3) in 0..1 and ``labels`` (K,) strings drawn
under each mesh; or
``faces_<k>``/``vertices_<k>`` pairs for meshes of different topology. With ``--rows N`` the K
meshes fill N rows left to right, top to bottom. ``render()`` does the same from Python.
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
    ap.add_argument("--rows", type=int, default=1)
    return ap.parse_args(argv)


def load_meshes(d):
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


def _label(bpy, scene, k, text):
    """A text object (dark, 7 cm, facing −Y) for mesh k's label, linked to ``scene``."""
    cu = bpy.data.curves.new(f"label{k}", "FONT")
    cu.body = text
    cu.size = 0.07
    cu.align_x = "CENTER"
    t = bpy.data.objects.new(f"label{k}", cu)
    t.rotation_euler = (math.pi / 2, 0, 0)
    tm = bpy.data.materials.new(f"tmat{k}")
    tm.diffuse_color = (0.1, 0.1, 0.1, 1.0)
    cu.materials.append(tm)
    scene.collection.objects.link(t)
    bpy.context.view_layer.update()
    return t


def _mesh_object(bpy, scene, k, Vs, F, color, vertex_color=None, use_vertex_colors=False):
    """Mesh k (vertices ``Vs`` (n, 3) metres, faces ``F`` (m, 3)), smooth shaded, with a
    material of ``color`` (3,) in 0..1 and, with ``use_vertex_colors``, a point colour attribute
    (``vertex_color`` (n, 3) in 0..1, or ``color`` everywhere when None)."""
    me = bpy.data.meshes.new(f"mesh{k}")
    me.from_pydata(Vs.tolist(), [], np.asarray(F).tolist())
    me.update()
    me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
    ob = bpy.data.objects.new(f"mesh{k}", me)
    scene.collection.objects.link(ob)
    mat = bpy.data.materials.new(f"mat{k}")
    mat.diffuse_color = (*[float(v) for v in color], 1.0)
    me.materials.append(mat)
    if use_vertex_colors:
        vc = vertex_color if vertex_color is not None else np.tile(color, (len(Vs), 1))
        attr = me.color_attributes.new(name="Col", type="FLOAT_COLOR", domain="POINT")
        rgba = np.concatenate([np.asarray(vc, np.float32), np.ones((len(Vs), 1), np.float32)], 1)
        attr.data.foreach_set("color", rgba.ravel())
        me.color_attributes.active_color = attr
    return ob


def _lay_out(bpy, scene, meshes, colors, labels, gap, rows, vertex_colors):
    """Place the meshes (and their labels) in ``rows`` rows left to right, ``gap`` metres apart;
    returns the bounding box (min (3,), max (3,)) of everything placed, metres."""
    cols = math.ceil(len(meshes) / rows)
    row_h = max(np.ptp(np.asarray(V)[:, 2]) for V, _ in meshes) + 0.35
    bbmin, bbmax = np.full(3, np.inf), np.full(3, -np.inf)
    x = 0.0
    for k, (V, F) in enumerate(meshes):
        r, c = divmod(k, cols)
        if c == 0:
            x = 0.0
        V = np.asarray(V, dtype=np.float64)
        w = np.ptp(V[:, 0])
        t = _label(bpy, scene, k, labels[k]) if k < len(labels) and labels[k] else None
        # each mesh in a slot as wide as it or its label, whichever is wider (labels never overlap)
        slot = max(w, t.dimensions.x if t is not None else 0.0)
        Vs = V + np.array([x + (slot - w) / 2 - V[:, 0].min(), 0.0, -r * row_h])
        x += slot + gap
        _mesh_object(bpy, scene, k, Vs, F, colors[k], vertex_colors[k] if vertex_colors is not None else None,
                     vertex_colors is not None)
        bbmin = np.minimum(bbmin, Vs.min(0))
        bbmax = np.maximum(bbmax, Vs.max(0))
        if t is not None:
            t.location = (float(Vs[:, 0].min() + w / 2), float(Vs[:, 1].min()) - 0.05, float(Vs[:, 2].min()) - 0.12)
            bbmin[2] = min(bbmin[2], Vs[:, 2].min() - 0.16)
            bbmin[0] = min(bbmin[0], Vs[:, 0].min() + w / 2 - t.dimensions.x / 2)
            bbmax[0] = max(bbmax[0], Vs[:, 0].min() + w / 2 + t.dimensions.x / 2)
    return bbmin, bbmax


def _camera(bpy, scene, bbmin, bbmax, size, view):
    """An orthographic camera 10 m out along ``view`` that frames the box (bbmin, bbmax) on an
    image of ``size`` (W, H) pixels, as the scene's camera."""
    from mathutils import Vector

    center = (bbmin + bbmax) / 2
    ext = bbmax - bbmin
    W, H = size
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    # ortho_scale spans the larger image side (sensor fit AUTO): on a portrait image it is the
    # height, so the width-based scale must grow by H / W there or the top row is cut off
    portrait = max(1.0, H / W)
    cam_data.ortho_scale = float(max(ext[0], ext[2] * W / H) * 1.08 * portrait)
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    dirs = {"front": (0.0, -1.0, 0.0), "side": (1.0, 0.0, 0.0), "three-quarter": (0.7, -0.7, 0.15)}
    dv = Vector(dirs[view]).normalized()
    cam.location = Vector(center.tolist()) + dv * 10.0
    cam.rotation_euler = (-dv).to_track_quat("-Z", "Y").to_euler()
    if view == "side":
        cam_data.ortho_scale = float(max(ext[1] + 0.3, ext[2] * W / H) * 1.08 * portrait)
    scene.camera = cam


def render(meshes, out, colors=None, labels=None, size=(1600, 800), view="front", gap=0.25, rows=1, vertex_colors=None):
    """Render ``meshes`` (list of (V (n, 3), F (m, 3))) to the PNG ``out``. Resets the session.

    ``vertex_colors``: optional list, per mesh (n, 3) colours in 0..1 or None (then its
    ``colors`` entry everywhere); with it the picture shows vertex colours."""
    import bpy

    colors = np.tile([0.8, 0.75, 0.7], (len(meshes), 1)) if colors is None else np.asarray(colors)
    labels = list(labels) if labels is not None else []
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    bbmin, bbmax = _lay_out(bpy, scene, meshes, colors, labels, gap, rows, vertex_colors)
    _camera(bpy, scene, bbmin, bbmax, size, view)
    W, H = size
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "MATERIAL" if vertex_colors is None else "VERTEX"
    scene.display.shading.show_cavity = True
    scene.display.shading.cavity_type = "WORLD"
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    scene.world = bpy.data.worlds.new("w")
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    print(f"wrote {out}")


def main() -> int:
    a = _args()
    d = dict(np.load(a.inp, allow_pickle=False))
    W, H = (int(s) for s in a.size.split("x"))
    vc = d.get("vertex_colors")
    render(load_meshes(d), a.out, d.get("colors"), [str(s) for s in d.get("labels", [])], (W, H), a.view, a.gap, a.rows,
           vertex_colors=list(vc) if vc is not None else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
