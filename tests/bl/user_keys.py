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

# the user's own keys under the extension's names: refused where it would write them, never
# muted, overwritten or deleted; the keys are the extension's by its mark, not by their names
for name, dz in (("CAPE_preview", 0.01), ("CAPE_bake_3", 0.02), ("CAPE_bake_99", 0.03)):
    kb = obj.shape_key_add(name=name, from_mix=False)
    co = _bl.coords(kb)
    co[:, 2] += dz
    kb.data.foreach_set("co", co.ravel())
    kb.value = 0.5
mine = _bl.snapshot(obj)
_bl.expect_error(bpy.ops.cape.dress, "has its own shape key named 'CAPE_preview', a name the extension uses")
_bl.expect_error(bpy.ops.cape.bake, "has its own shape key named 'CAPE_bake_3'", frame_start=1, frame_end=6)
_bl.assert_same(mine, _bl.snapshot(obj), "refused Dress and Bake")
obj.data.shape_keys.key_blocks["CAPE_preview"].name = "Mine"  # the user frees the preview name
assert bpy.ops.cape.dress() == {"FINISHED"}
assert bpy.ops.cape.bake(frame_start=4, frame_end=8) == {"FINISHED"}
keys = obj.data.shape_keys.key_blocks
assert {f"CAPE_bake_{f}" for f in range(4, 9)} | {"CAPE_bake_3", "CAPE_bake_99", "Mine"} <= set(keys.keys())
for name, dz in (("Mine", 0.01), ("CAPE_bake_3", 0.02), ("CAPE_bake_99", 0.03)):
    kb = keys[name]
    assert not kb.mute and abs(kb.value - 0.5) < 1e-6, name  # the bake mutes and keys only its own
    assert abs((_bl.coords(kb) - _bl.coords(keys["Basis"]))[:, 2] - dz).max() < 1e-6, name
# a key of the extension the user deleted and made again under its name is the user's
kb = keys["CAPE_bake_5"]
co = _bl.coords(kb)
obj.shape_key_remove(kb)
again = obj.shape_key_add(name="CAPE_bake_5", from_mix=False)
again.data.foreach_set("co", (co + 0.001).ravel())
assert bpy.ops.cape.clear() == {"FINISHED"}
left = sorted(k.name for k in obj.data.shape_keys.key_blocks)
assert left == sorted(["Basis", "Belly", "Mine", "CAPE_bake_3", "CAPE_bake_99", "CAPE_bake_5"]), left

# a file baked before the keys were marked: its keys become the extension's when it is opened
bpy.ops.object.select_all(action="DESELECT")
for name in ("Mine", "CAPE_bake_3", "CAPE_bake_99", "CAPE_bake_5"):
    obj.shape_key_remove(obj.data.shape_keys.key_blocks[name])
assert bpy.ops.cape.bake(frame_start=1, frame_end=3) == {"FINISHED"}
del obj.data.shape_keys["cape_owned"]
import os, tempfile  # noqa: E401,E402

path = os.path.join(tempfile.mkdtemp(), "legacy.blend")
name = obj.name
bpy.ops.wm.save_as_mainfile(filepath=path)
bpy.ops.wm.open_mainfile(filepath=path)
obj = bpy.data.objects[name]
_bl.activate(obj)
assert bpy.ops.cape.clear() == {"FINISHED"}
assert sorted(k.name for k in obj.data.shape_keys.key_blocks) == ["Basis", "Belly"]

# frames changed in Edit Mode: the preview waits (leaving Edit Mode writes the edit mesh's keys
# back, a write meanwhile would be lost and the key no longer the extension's), then follows
sk = _bl.addon("blender.io.shapekeys")
assert bpy.ops.cape.dress() == {"FINISHED"}
at1 = _bl.offsets(obj, "CAPE_preview").copy()
bpy.ops.object.mode_set(mode="EDIT")
bpy.context.scene.frame_set(6)
assert obj.cape.status.startswith("Live preview paused in Edit Mode")
bpy.ops.object.mode_set(mode="OBJECT")
assert sk.owns(obj, "CAPE_preview"), "the preview key was lost in Edit Mode"
bpy.context.scene.frame_set(7)
assert sk.owns(obj, "CAPE_preview") and obj.cape.status == "" and abs(_bl.offsets(obj, "CAPE_preview") - at1).max() > 1e-4
print("USER KEYS OK")
