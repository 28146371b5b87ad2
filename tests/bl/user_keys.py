"""A mesh with its own shape keys and their animation: dress, bake, clear leave them exactly."""
import bpy

import _bl

_bl.enable()
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(12)
basis = obj.shape_key_add(name="Basis", from_mix=False)
smile = obj.shape_key_add(name="Belly", from_mix=False)
co = _bl.coords(smile)
co[:, 1] -= 0.01 * (co[:, 2] > 0.9) * (co[:, 2] < 1.1)
smile.data.foreach_set("co", co.ravel())
smile.value = 0.3
smile.keyframe_insert("value", frame=1)
smile.value = 0.8
smile.keyframe_insert("value", frame=12)
bpy.context.scene.frame_set(1)
before = _bl.snapshot(obj)
_bl.activate(obj)
assert bpy.ops.cape.dress() == {"FINISHED"}
assert not obj.cape.created_basis  # the user's Basis is reused
assert bpy.ops.cape.bake(frame_start=1, frame_end=12) == {"FINISHED"}
names = [k.name for k in obj.data.shape_keys.key_blocks]
assert names[:2] == ["Basis", "Belly"] and len(names) == 14
assert len(_bl.fcurves_of(obj.data.shape_keys)) == 13  # the user's curve + 12
# the user's key still animates as before
bpy.context.scene.frame_set(12)
assert abs(obj.data.shape_keys.key_blocks["Belly"].value - 0.8) < 1e-6
bpy.context.scene.frame_set(1)
assert bpy.ops.cape.clear() == {"FINISHED"}
after = _bl.snapshot(obj)
after.pop("settings"), before.pop("settings")
_bl.assert_same(before, after, "clear with user shape keys")
print("USER KEYS OK")
