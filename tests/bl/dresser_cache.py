"""The live preview's cached Dresser is rebuilt when a bone-map entry changes (its key holds the
map's content, not the collection) and reused while nothing changes."""
import bpy
import numpy as np

import _bl

_bl.enable()
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(12)
_bl.activate(obj)
assert bpy.ops.cape.dress() == {"FINISHED"}
dresser = _bl.addon("blender.io.dresser")
baking = _bl.addon("blender.bake.bake")
d1, _ = dresser.cached_dresser(obj)
assert dresser.cached_dresser(obj)[0] is d1  # nothing changed: reused
scn = bpy.context.scene
scn.frame_set(6)
before = _bl.offsets(obj, "CAPE_preview")
entry = next(it for it in obj.cape.bone_map if it.joint == "L_Knee")
entry.bone = "R_Knee"  # one entry edited
d2, _ = dresser.cached_dresser(obj)
assert d2 is not d1 and d2.bone_map["L_Knee"] == "R_Knee", "a stale Dresser after editing the bone map"
scn.frame_set(7)
scn.frame_set(6)
assert np.abs(_bl.offsets(obj, "CAPE_preview") - before).max() > 1e-4  # the preview follows the new map
print("DRESSER CACHE OK")

# a BakeJob dropped without cancel() does not leave the live preview suspended
import gc  # noqa: E402

job = baking.BakeJob(bpy.context, obj, 1, 12)
job.step(0.01)
scn.frame_set(3)
during = _bl.offsets(obj, "CAPE_preview").copy()
scn.frame_set(4)
assert np.array_equal(_bl.offsets(obj, "CAPE_preview"), during)  # a running bake holds the preview still
del job
gc.collect()
scn.frame_set(5)
assert not np.array_equal(_bl.offsets(obj, "CAPE_preview"), during), "the live preview stayed suspended"
print("DROPPED JOB OK")
