"""The Alembic file written by scripts/bake_anim.py --demo is readable and animated."""
import sys

import bpy
import numpy as np

import _bl

abc, blend = sys.argv[-2], sys.argv[-1]
bpy.ops.wm.open_mainfile(filepath=blend)
_bl.enable()
src = bpy.data.objects["CAPE Body"]
assert src.cape.baked and (src.cape.baked_start, src.cape.baked_end) == (1, 30)
assert src.cape.outfit == "longlong" and src.cape.seed == 4
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
assert len(meshes) == 1, meshes
scn = bpy.context.scene
frames = {}
for f in (1, 15, 30):
    scn.frame_set(f)
    frames[f] = _bl.evaluated_world(meshes[0])
    assert frames[f].shape == (13718, 3) and np.isfinite(frames[f]).all()
assert np.abs(frames[1] - frames[30]).max() > 0.02
print("ALEMBIC OK")
