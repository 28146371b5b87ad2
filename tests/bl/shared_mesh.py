"""A dressed body whose mesh a linked duplicate (Alt+D) shares: Dress, Bake, Clear and Resample
refuse with one message naming the duplicate, the live preview stops updating (its status
says why) and the duplicate, on its own armature at rest, is never changed; once the mesh is
single-user, dressing works again."""
import sys

import bpy
import numpy as np

import _bl

bundle = sys.argv[-1]
obj, arm = _bl.dressed_body(bundle, 8)
scn = bpy.context.scene
arm2 = arm.copy()
arm2.data = arm.data.copy()
arm2.animation_data_clear()  # the duplicate's rig stays at rest
scn.collection.objects.link(arm2)
dup = obj.copy()  # a linked duplicate: the same mesh data
scn.collection.objects.link(dup)
dup.name = "Twin"
dup.modifiers["Armature"].object = arm2
dup.location.x = 1.0
bpy.context.view_layer.update()
assert dup.data == obj.data
scn.frame_set(4)  # the frame change refuses too: the preview key keeps frame 1's pose


def dup_state():
    return _bl.evaluated_world(dup), _bl.snapshot(dup)


before_pts, before = dup_state()
assert "shared with Twin" in obj.cape.status, obj.cape.status
_bl.activate(obj)
for op, kw in ((bpy.ops.cape.dress, {}), (bpy.ops.cape.bake, {"frame_start": 1, "frame_end": 4}),
               (bpy.ops.cape.clear, {}), (bpy.ops.cape.resample, {"seed": 9})):
    _bl.expect_error(op, "mesh 'CAPE Body' is shared with Twin (a linked duplicate)", **kw)
    pts, snap = dup_state()
    _bl.assert_same(before, snap, f"the duplicate after {op.idname_py()}")
    assert np.abs(pts - before_pts).max() == 0.0, op.idname_py()
scn.frame_set(6)
assert np.abs(dup_state()[0] - before_pts).max() == 0.0  # no frame change writes through it either
# single-user again: Dress works on the original alone
obj.data = obj.data.copy()
_bl.activate(obj)
assert bpy.ops.cape.dress() == {"FINISHED"}
assert obj.cape.status == "", obj.cape.status
assert np.abs(dup_state()[0] - before_pts).max() == 0.0
print("SHARED MESH OK")
