"""Import an Alembic file into an empty scene and write the first mesh's world points at the
given frames: abc_points.py FILE.abc OUT.npz F1,F2,..."""
import sys

import bpy
import numpy as np

abc, out, frames = sys.argv[-3], sys.argv[-2], [int(f) for f in sys.argv[-1].split(",")]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
obj = next(o for o in bpy.context.scene.objects if o.type == "MESH")
pts = {}
for f in frames:
    bpy.context.scene.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    M = np.array(ev.matrix_world)
    ev.to_mesh_clear()
    pts[f"f{f}"] = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
np.savez(out, **pts)
print("ABC POINTS OK")
