"""Every bad input gives one clear message and changes nothing."""
import json
import os
import shutil
import sys

import bpy
import numpy as np

import _bl

tmp = sys.argv[-1]
mod = _bl.enable()
_bl.clean_scene()
scn = bpy.context.scene
obj, arm = _bl.add_body_with_motion(12)
state = _bl.addon("blender.io.state")
dresser = _bl.addon("blender.io.dresser")
baking = _bl.addon("blender.bake.bake")


def check(target, op, fragment, **kw):
    _bl.activate(target)
    before = _bl.snapshot(target)
    frame = scn.frame_current
    msg = _bl.expect_error(op, fragment, **kw)
    _bl.assert_same(before, _bl.snapshot(target), f"after error {fragment!r}")
    assert scn.frame_current == frame
    print("ok:", msg.strip().splitlines()[0][:160])


# wrong vertex count: a cube rigged to the armature
bpy.ops.mesh.primitive_cube_add()
cube = bpy.context.view_layer.objects.active
m = cube.modifiers.new("Armature", "ARMATURE")
m.object = arm
check(cube, bpy.ops.cape.dress, "Cube has another topology than the bundle's body (8 vertices, the bundle's body 13718): fit it first")

# right vertex count, other topology: the body's triangles shuffled
me = obj.data.copy()
co = np.empty(len(me.vertices) * 3, np.float32)
me.vertices.foreach_get("co", co)
tris = np.empty(len(me.polygons) * 3, np.int32)
me.polygons.foreach_get("vertices", tris)
tris = tris.reshape(-1, 3)[::-1].copy()
me2 = bpy.data.meshes.new("shuffled")
me2.from_pydata(co.reshape(-1, 3).tolist(), [], tris.tolist())
shuf = bpy.data.objects.new("Shuffled", me2)
scn.collection.objects.link(shuf)
m = shuf.modifiers.new("Armature", "ARMATURE")
m.object = arm
check(shuf, bpy.ops.cape.dress, "different triangle list")

# quads
me3 = obj.data.copy()
quad = bpy.data.objects.new("Quads", me3)
scn.collection.objects.link(quad)
quad.modifiers.new("Armature", "ARMATURE").object = arm
_bl.activate(quad)
bpy.ops.object.mode_set(mode="EDIT")
bpy.ops.mesh.select_all(action="SELECT")
bpy.ops.mesh.tris_convert_to_quads()
bpy.ops.object.mode_set(mode="OBJECT")
check(quad, bpy.ops.cape.dress, "faces that are not triangles")

# no armature modifier / modifier without armature
noarm = bpy.data.objects.new("NoArm", obj.data.copy())
scn.collection.objects.link(noarm)
check(noarm, bpy.ops.cape.dress, "has no Armature modifier")
noarm.modifiers.new("Armature", "ARMATURE")
check(noarm, bpy.ops.cape.dress, "has no armature object")

# unmapped bone, and a bone map naming a bone the armature lacks
_bl.activate(obj)
item = [it for it in obj.cape.bone_map if it.joint == "L_Elbow"][0]
item.bone = ""
check(obj, bpy.ops.cape.dress, "bone map incomplete: L_Elbow not mapped")
check(obj, bpy.ops.cape.bake, "bone map incomplete: L_Elbow not mapped", frame_start=1, frame_end=4)
item.bone = "forearm_twist"
check(obj, bpy.ops.cape.dress, "bone map names bones the armature lacks: L_Elbow → forearm_twist")
item.bone = "L_Elbow"

# a bundle that fails validation (corrupt decoder), and one that is not there
bad = os.path.join(tmp, "bad_bundle")
shutil.copytree(state.default_bundle_dir(), bad)
with open(os.path.join(bad, "decoder.onnx"), "r+b") as fh:
    fh.truncate(4096)
obj.cape.bundle_path = bad
check(obj, bpy.ops.cape.dress, "decoder.onnx is not a loadable ONNX model")
bad2 = os.path.join(tmp, "bad_version")
shutil.copytree(state.default_bundle_dir(), bad2)
with open(os.path.join(bad2, "bundle.json")) as fh:
    man = json.load(fh)
man["format_version"] = 7
with open(os.path.join(bad2, "bundle.json"), "w") as fh:
    json.dump(man, fh)
obj.cape.bundle_path = bad2
check(obj, bpy.ops.cape.bake, "unknown format version 7", frame_start=1, frame_end=4)
check(obj, bpy.ops.cape.resample, "unknown format version 7", seed=5)  # Resample names the defect, the seed stays
bad3 = os.path.join(tmp, "huge_latent")
shutil.copytree(state.default_bundle_dir(), bad3)
man["format_version"], man["latent_size"] = 1, 10**9
with open(os.path.join(bad3, "bundle.json"), "w") as fh:
    json.dump(man, fh)
obj.cape.bundle_path = bad3
check(obj, bpy.ops.cape.resample, "latent_size is 1,000,000,000, beyond", seed=5)  # refused before allocating z
obj.cape.bundle_path = os.path.join(tmp, "no_such_bundle")
check(obj, bpy.ops.cape.dress, "is not a folder (set in the object's Bundle Override (CAPE ▸ Model): clear it")
obj.cape.bundle_path = ""
prefs = bpy.context.preferences.addons[_bl.EXT].preferences
prefs.bundle_dir = os.path.join(tmp, "no_such_bundle")
check(obj, bpy.ops.cape.dress, "is not a folder (set in the add-on preferences' model bundle")
prefs.bundle_dir = ""

# huge and empty frame ranges
check(obj, bpy.ops.cape.bake, "has 100000 frames; at most 5000", frame_start=1, frame_end=100000)
check(obj, bpy.ops.cape.bake, "is empty (end before start)", frame_start=10, frame_end=3)

# NaN in the style code
assert bpy.ops.cape.dress() == {"FINISHED"}
bpy.ops.cape.clear()
dresser.set_z(obj, np.full(len(obj.cape.z) or 18, np.nan, np.float32))
check(obj, bpy.ops.cape.dress, "z contains NaN")
check(obj, bpy.ops.cape.bake, "z contains NaN", frame_start=1, frame_end=3)
obj.cape.seed = 3

# Alembic without a bake; encode from a mesh of another topology
check(obj, bpy.ops.cape.export_alembic, "has no bake", filepath=os.path.join(tmp, "x.abc"))
obj.cape.encode_source = cube
check(obj, bpy.ops.cape.encode, "has 8 vertices, the bundle needs 13718")
assert not os.path.exists(os.path.join(tmp, "x.abc"))

# cancel mid-bake (what Esc does in the modal operator): nothing changes, frame restored
assert bpy.ops.cape.bake(frame_start=1, frame_end=6) == {"FINISHED"}  # an earlier bake to keep
scn.frame_set(3)
before = _bl.snapshot(obj)
job = baking.BakeJob(bpy.context, obj, 1, 12)
job.step(0.0)
job.step(0.0)
assert 0 < job.progress < 1
job.cancel()
after = _bl.snapshot(obj)
_bl.assert_same(before, after, "cancelled bake")
assert scn.frame_current == 3
job2 = baking.BakeJob(bpy.context, obj, 1, 12)
while job2.phase != "decode":
    job2.step(0.01)
job2.step(0.0)
job2.cancel()
_bl.assert_same(before, _bl.snapshot(obj), "bake cancelled while decoding")
# a re-bake replaces the earlier one
assert bpy.ops.cape.bake(frame_start=2, frame_end=5) == {"FINISHED"}
assert [k.name for k in obj.data.shape_keys.key_blocks] == ["Basis"] + [f"CAPE_bake_{f}" for f in range(2, 6)]
assert len(_bl.fcurves_of(obj.data.shape_keys)) == 4
print("BAD INPUTS OK")
