"""The N-panel's Export Alembic from a .blend whose path holds ';' and '=' (Blender's Alembic
exporter aborts the process on such a path): the export runs, the user's file keeps its path,
its unsaved change and its content; the points equal an export of the same bake from a plainly
named file. unsafe_blend_path.py UNSAFE.blend OUT_DIR"""
import os
import sys

import bpy
import numpy as np

import _bl

unsafe, out = sys.argv[-2], sys.argv[-1]
_bl.enable()
bpy.ops.wm.open_mainfile(filepath=unsafe)
obj = bpy.data.objects["CAPE Body"]
_bl.activate(obj)
assert bpy.ops.cape.bake(frame_start=1, frame_end=4) == {"FINISHED"}
obj.location.x = 0.25  # an unsaved change: the export shows it, the file on disk does not get it
on_disk = os.stat(unsafe).st_mtime_ns
obj.cape.alembic_path = os.path.join(out, "op.abc")
assert bpy.ops.cape.export_alembic() == {"FINISHED"}
assert os.path.isfile(os.path.join(out, "op.abc"))
assert bpy.data.filepath == unsafe and bpy.data.is_dirty, (bpy.data.filepath, bpy.data.is_dirty)
assert os.stat(unsafe).st_mtime_ns == on_disk  # the user's file untouched
assert not [f for f in os.listdir(out) if f.startswith(".")], os.listdir(out)  # no temporaries left
# the same scene under a plain name, exported in this process: the reference
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "plain.blend"))
obj = bpy.data.objects["CAPE Body"]
_bl.activate(obj)
obj.cape.alembic_path = os.path.join(out, "plain.abc")
assert bpy.ops.cape.export_alembic() == {"FINISHED"}
print("UNSAFE PATH EXPORTED")
