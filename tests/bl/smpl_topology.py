"""A bundle on SMPL topology dresses the user's own SMPL rig directly, without a fit.

Inputs (written by the test, tests/test_extension.py ``cape_smpl_bundle``): <tmp>/SMPL_FAKE.npz
(the made-up "SMPL model" of a fake CAPE release: v_template, f, weights, J_regressor,
kintree_table, on a 6,890-vertex capsule) and <tmp>/bundle (exported from a network trained on
that release). The rig is built here as a user's SMPL import would be, not by Add Body: the
model's template turned Z up, an armature with SMPL's bone names at the model's joints, vertex
groups from its weights, an Armature modifier, the mesh parented to the armature.
"""
import json
import os
import sys
import time

import bpy
import numpy as np
from mathutils import Matrix

import _bl

tmp = sys.argv[-1]
t0 = time.time()
_bl.enable()
_bl.clean_scene()
core_body = _bl.addon("core.body")
rotations = _bl.addon("core.rotations")
runtime = _bl.addon("core.runtime")
dresser = _bl.addon("blender.io.dresser")
fitting = _bl.addon("blender.io.fitting")
scene_mod = _bl.addon("blender.io.shapekeys")
state = _bl.addon("blender.io.state")
bundle_dir = os.path.join(tmp, "bundle")
model = np.load(os.path.join(tmp, "SMPL_FAKE.npz"))
C = core_body.SMPL_TO_ZUP  # SMPL's frame (Y up, facing +Z) → Blender's (Z up, facing -Y)
V = model["v_template"] @ C.T
F = model["f"].astype(np.int64)
J = (model["J_regressor"] @ model["v_template"]) @ C.T
parents = [-1] + [int(p) for p in model["kintree_table"][0, 1:]]
names = list(core_body.SMPL_JOINT_NAMES)
W = model["weights"]
assert len(V) == 6890 and W.shape == (6890, 24)

# ---- the user's SMPL rig
coll = bpy.context.scene.collection
arm = bpy.data.objects.new("SMPL-male", bpy.data.armatures.new("SMPL-male"))
coll.objects.link(arm)
_bl.activate(arm)
bpy.ops.object.mode_set(mode="EDIT")
ebs = []
for j, name in enumerate(names):
    eb = arm.data.edit_bones.new(name)
    eb.head = J[j]
    kids = [k for k, p in enumerate(parents) if p == j]
    tail = J[kids].mean(0) if kids else J[j] + [0.0, 0.0, 0.05]
    eb.tail = tail if np.linalg.norm(tail - J[j]) > 0.01 else J[j] + [0.0, 0.0, 0.05]
    ebs.append(eb)
for j, p in enumerate(parents):
    if p >= 0:
        ebs[j].parent = ebs[p]
bpy.ops.object.mode_set(mode="OBJECT")
me = bpy.data.meshes.new("SMPL-mesh-male")
me.from_pydata(V.tolist(), [], F.tolist())
me.update()
obj = bpy.data.objects.new("SMPL-mesh-male", me)
coll.objects.link(obj)
obj.parent = arm
for j, name in enumerate(names):
    vg = obj.vertex_groups.new(name=name)
    for i in np.flatnonzero(W[:, j] > 1e-4):
        vg.add([int(i)], float(W[i, j]), "REPLACE")
mod = obj.modifiers.new("Armature", "ARMATURE")
mod.object = arm
print(f"rig built in {time.time() - t0:.1f} s")

# ---- a pose: SMPL axis-angle rotations, set on the pose bones (bone-local)
rng = np.random.default_rng(5)
pose = rng.normal(scale=0.3, size=(24, 3))
R = rotations.axis_angle_to_matrix(pose)  # (24, 3, 3) SMPL frame
for j, name in enumerate(names):
    B = np.array(arm.data.bones[name].matrix_local)[:3, :3]
    pb = arm.pose.bones[name]
    pb.rotation_mode = "QUATERNION"
    pb.rotation_quaternion = Matrix((B.T @ (C @ R[j] @ C.T) @ B).tolist()).to_quaternion()
bpy.context.view_layer.update()

# ---- point the object at the SMPL bundle, map the bones, dress
obj.cape.bundle_path = bundle_dir
obj.cape.keep_outside = False  # the raw decoder output, to compare with onnxruntime's
_bl.activate(obj)
bundle = state.bundle_for(obj)
assert bundle.vertex_count == 6890 and not bundle.redistributable, (bundle.vertex_count, bundle.manifest.get("redistributable"))
assert fitting.same_topology(obj, bundle), "the SMPL rig should have the bundle body's topology"
assert bpy.ops.cape.detect_bones() == {"FINISHED"}
bone_map = {it.joint: it.bone for it in obj.cape.bone_map}
assert all(bone_map[j] == j for j in ["Pelvis", *bundle.condition_joints]), bone_map
t1 = time.time()
assert bpy.ops.cape.dress() == {"FINISHED"}  # no fit: Dress refuses another topology without one
print(f"dressed in {time.time() - t1:.1f} s")
# dressed without a fit: none stored, none used
assert not obj.cape.fit_info and not any(a.name.startswith("cape_fit_") for a in obj.data.attributes)
d, _ = dresser.make_dresser(obj)
assert d.fit is None and fitting.stored_fit(obj, bundle) is None
_bl.expect_error(bpy.ops.cape.fit, "already has the bundle body's topology")

# ---- the preview key holds the decoder's output for this pose (onnxruntime, bundle frame → Z up)
want_pose = core_body.pose_features(bundle.body.smpl_pose_to_rotmats(pose.reshape(1, 72)))
got_pose = d.pose_features(dresser.current_pose(d, arm))
assert np.abs(got_pose - want_pose).max() < 1e-5, np.abs(got_pose - want_pose).max()
z = np.array([it.value for it in obj.cape.z], np.float32)
assert np.array_equal(z, runtime.sample_z(obj.cape.seed, bundle.latent_size))
outfit = runtime.outfit_one_hot(bundle, obj.cape.outfit)
(dec,) = bundle.session("decoder").run(["offsets"], {"z": z[None], "pose": want_pose.astype(np.float32), "outfit": outfit})
want = obj.cape.strength * dec[0] @ C.T
got = _bl.offsets(obj, scene_mod.PREVIEW_KEY)
err = float(np.abs(got - want).max())
size = float(np.linalg.norm(want, axis=1).max())
print(f"preview vs decoder: max error {err:.2e} m, largest offset {size:.4f} m")
assert size > 1e-3 and float(np.linalg.norm(got, axis=1).max()) > 1e-3, size  # there is clothing
assert err < 1e-5, (err, size)
# another pose, another clothing (the key follows the pose, not a rest-pose decode)
rest = bundle.session("decoder").run(["offsets"], {"z": z[None], "outfit": outfit,
                                                  "pose": np.tile(np.eye(3, dtype=np.float32).ravel(), (1, 14))})[0][0]
assert np.abs(rest @ C.T - got).max() > 10 * err, "the preview does not depend on the pose"
with open(os.path.join(tmp, "smpl_dressed.json"), "w") as fh:
    json.dump({"error": err, "largest_offset": size, "seconds": time.time() - t0}, fh)
print("SMPL TOPOLOGY OK")
