"""Render the fit picture for the user guide: two stand-in bodies of other topologies (the
open body remeshed to 6,890 vertices with SMPL-FBX bone names; a taller, heavier anny body
remeshed, SMPL-X names), each dressed through its fit, at a few frames of the demo motion.

    python scripts/render_fit_demo.py OUT.png [--outfit longlong] [--seed 3]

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
from cape_cli import addon_module, ensure_addon, op  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--outfit", default="longlong")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frames", default="30,75,105")
    a = ap.parse_args()
    from capenet.body.anny_body import build_default_body
    from capenet.body.standins import remesh, smpl_fbx_names, smplx_names
    from cape_addon.core.body import Body
    from cape_addon.core.motion import demo_motion

    import bpy

    ensure_addon()
    dress = addon_module(bpy, "blender.dress")
    state = addon_module(bpy, "blender.state")
    scene = addon_module(bpy, "blender.scene")
    body = Body.load(os.path.join(os.path.dirname(HERE), "models", "bodies", "anny_default.npz"))
    targets = [("SMPL-FBX names, 6,890 vertices", remesh(body, 6890), smpl_fbx_names(body.joint_names)),
               ("SMPL-X names, taller and heavier", remesh(build_default_body({"height": 0.75, "weight": 0.8}), 6890),
                smplx_names(body.joint_names))]
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scn = bpy.context.scene
    scn.render.fps = 24
    poses, transl = demo_motion(120, 24)
    with tempfile.TemporaryDirectory() as tmp:
        motion = os.path.join(tmp, "motion.npz")
        np.savez(motion, poses=poses, trans=transl, mocap_framerate=np.array(24.0))
        frames = [int(f) for f in a.frames.split(",")]
        rows = []
        for label, b, names in targets:
            obj, arm = dress.create_rigged_body(bpy.context, b, names, label)
            bpy.context.view_layer.objects.active = arm
            op(bpy.ops.cape.import_pose, filepath=motion, frame_start=1)
            bpy.context.view_layer.objects.active = obj
            obj.cape.outfit, obj.cape.seed = a.outfit, a.seed
            op(bpy.ops.cape.dress, fit=True)
            faces = np.array([p.vertices[:] for p in obj.data.polygons])
            row = []
            for f in frames:
                scn.frame_set(f)
                row.append((scene.evaluated_world(obj), faces, f"{label} · frame {f}"))
            rows.append(row)
            obj.cape.live = False
            obj.hide_set(True)
            arm.hide_set(True)
        bundle = state.bundle_for(None, networks=False)
        from render_meshes import render

        meshes = [(V, F) for row in rows for V, F, _ in row]
        labels = [l for row in rows for _, _, l in row]
        colors = [(0.35, 0.5, 0.75)] * len(frames) + [(0.4, 0.65, 0.45)] * len(frames)
        render(meshes, os.path.abspath(a.out), colors, labels, (600 * len(frames), 1500), "front", 0.35, 2)
        print(f"render_fit_demo: {bundle.name}: wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
