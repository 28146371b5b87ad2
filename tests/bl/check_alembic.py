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
# --materials: the garments as material slots, vertex groups and faces
assert [m.name for m in src.data.materials] == ["CAPE_skin", "CAPE_top", "CAPE_bottom"], list(src.data.materials)
idx = np.zeros(len(src.data.polygons), np.int32)
src.data.polygons.foreach_get("material_index", idx)
assert (np.bincount(idx, minlength=3) > 500).all() and {"CAPE_top", "CAPE_bottom"} <= {g.name for g in src.vertex_groups}
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
assert len(meshes) == 1, meshes
# the Alembic carries the garments as face sets (imported as material slots)
names = {m.name.split(".")[0] for m in meshes[0].data.materials if m}
assert {"CAPE_top", "CAPE_bottom"} <= names, names
scn = bpy.context.scene
frames = {}
for f in (1, 15, 30):
    scn.frame_set(f)
    frames[f] = _bl.evaluated_world(meshes[0])
    assert frames[f].shape == (13718, 3) and np.isfinite(frames[f]).all()
assert np.abs(frames[1] - frames[30]).max() > 0.02
print("ALEMBIC OK")
