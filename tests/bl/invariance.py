"""The same motion gives the same displacements whatever the armature object's rotation and
scale, the bones' roll, or the scene's unit scale."""
import math

import bpy
import numpy as np

import _bl

_bl.enable()
_bl.clean_scene()
scn = bpy.context.scene
N = 8


def bake(obj):
    _bl.activate(obj)
    assert bpy.ops.cape.bake(frame_start=1, frame_end=N) == {"FINISHED"}
    return np.stack([_bl.offsets(obj, f"CAPE_bake_{f}") for f in range(1, N + 1)])


ref_obj, ref_arm = _bl.add_body_with_motion(N, name="Ref")
ref = bake(ref_obj)
assert np.abs(ref).max() > 1e-3
assert np.abs(ref[0] - ref[-1]).max() > 1e-4  # the pose matters

# 1. armature object rotated 90 degrees and scaled 2x (the mesh is parented to it)
obj, arm = _bl.add_body_with_motion(N, name="Turned")
arm.rotation_euler = (0.0, 0.0, math.pi / 2)
arm.scale = (2.0, 2.0, 2.0)
arm.location = (3.0, -1.0, 0.5)
got = bake(obj)
err = np.abs(got - ref).max()
assert err < 1e-5, f"rotated/scaled armature: {err}"
scn.frame_set(4)
w = _bl.evaluated_world(obj)
assert np.ptp(w[:, 2]) > 3.0  # really twice as tall in the world

# 2. the mesh object (not parented) rotated relative to the armature: the modifier works in
#    armature space, so does the feature extraction
obj3, arm3 = _bl.add_body_with_motion(N, name="Loose")
obj3.parent = None
arm3.rotation_euler = (0.0, 0.0, math.pi / 2)
obj3.rotation_euler = (0.0, 0.0, math.pi / 2)
got = bake(obj3)
assert np.abs(got - ref).max() < 1e-5, np.abs(got - ref).max()

# 3. bone roll changed on every bone (motion re-keyed for the new rest orientation)
obj4, arm4 = _bl.add_body_with_motion(N, name="Rolled")
arm4.animation_data_clear()
_bl.activate(arm4)
bpy.ops.object.mode_set(mode="EDIT")
for i, eb in enumerate(arm4.data.edit_bones):
    eb.roll += 0.4 + 0.3 * i
bpy.ops.object.mode_set(mode="OBJECT")
_bl.key_motion(obj4, arm4, N)
got = bake(obj4)
assert np.abs(got - ref).max() < 1e-5, np.abs(got - ref).max()

# 4. scene unit scale 0.01: Add Body builds the body in scene units (100x), offsets follow
scn.unit_settings.scale_length = 0.01
obj5, arm5 = _bl.add_body_with_motion(N, name="Centimetres")
assert abs(np.ptp([v.co.z for v in obj5.data.vertices]) - 162.6) < 2.0
got = bake(obj5) * 0.01  # scene units -> metres
assert np.abs(got - ref).max() < 1e-5, np.abs(got - ref).max()
print("INVARIANCE OK")
