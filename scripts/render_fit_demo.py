"""Render the fit picture for the user guide: three bodies of other shapes and topologies (the
open body remeshed to 12,000 vertices with SMPL-FBX bone names; a heavy anny woman and a slim
short anny man, remeshed, SMPL-X names), each dressed through its fit (skeleton alignment, shape
space and smooth ICP) in two outfits, at one frame of the demo motion.

    python scripts/render_fit_demo.py OUT.png [--outfits longlong,shortshort] [--seed 3] [--frame 30]

Needs the checkout (capenet, anny) besides bpy.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from cape_cli import addon_module, ensure_addon, op, script_log  # noqa: E402

log = script_log("render_fit_demo")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--outfits", default="longlong,shortshort")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frame", type=int, default=30)
    a = ap.parse_args()
    from capenet.body.anny_body import build_default_body
    from capenet.body.standins import remesh, smpl_fbx_names, smplx_names
    from cape_addon.core.body import Body
    from cape_addon.core.motion import demo_motion

    import bpy

    ensure_addon()
    rigging = addon_module(bpy, "blender.io.body")
    state = addon_module(bpy, "blender.io.state")
    scene = addon_module(bpy, "blender.io.scene")
    body = Body.load(os.path.join(os.path.dirname(HERE), "models", "bodies", "anny_default.npz"))
    targets = [("default shape, 12,000 vertices", remesh(body, 12000), smpl_fbx_names(body.joint_names)),
               ("heavy woman", remesh(build_default_body({"gender": 1.0, "weight": 1.0, "muscle": 0.0}), 12000),
                smplx_names(body.joint_names)),
               ("slim short man", remesh(build_default_body({"gender": 0.0, "weight": 0.0, "height": 0.0}), 12000),
                smplx_names(body.joint_names))]
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scn = bpy.context.scene
    scn.render.fps = 24
    poses, transl = demo_motion(120, 24)
    outfits = a.outfits.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        motion = os.path.join(tmp, "motion.npz")
        np.savez(motion, poses=poses, trans=transl, mocap_framerate=np.array(24.0))
        shots = {o: [] for o in outfits}
        for label, b, names in targets:
            obj, arm = rigging.create_rigged_body(bpy.context, b, names, label)
            bpy.context.view_layer.objects.active = arm
            op(bpy.ops.cape.import_pose, filepath=motion, frame_start=1)
            bpy.context.view_layer.objects.active = obj
            obj.cape.outfit, obj.cape.seed = outfits[0], a.seed
            scn.frame_set(a.frame)
            op(bpy.ops.cape.dress, fit=True)
            faces = np.array([p.vertices[:] for p in obj.data.polygons])
            for o in outfits:
                obj.cape.outfit = o  # the live preview follows
                kbs = obj.data.shape_keys.key_blocks
                moved = np.linalg.norm(scene.key_coords(kbs["CAPE_preview"]) - scene.key_coords(kbs["Basis"]), axis=1)
                shots[o].append((scene.evaluated_world(obj), faces, f"{label} · {o}", moved > 2e-3))
            obj.cape.live = False
            obj.hide_set(True)
            arm.hide_set(True)
        bundle = state.bundle_for(None, networks=False)
        from render_meshes import render

        rows = [shots[o] for o in outfits]
        meshes = [(V, F) for row in rows for V, F, _, _ in row]
        labels = [l for row in rows for _, _, l, _ in row]
        skin, cloth = np.array([0.78, 0.66, 0.58]), np.array([0.3, 0.45, 0.75])
        # clothed vertices (moved more than 2 mm by the clothing) in blue, bare skin in skin tone
        vcols = [np.where(c[:, None], cloth, skin) for row in rows for _, _, _, c in row]
        render(meshes, os.path.abspath(a.out), None, labels, (600 * len(targets), 750 * len(outfits)), "front", 0.35,
               len(outfits), vertex_colors=vcols)
        log.info(f"{bundle.name}: wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
