"""Dress meshes of other topologies through the fit; drive SMPL-named armatures with a pose file.

Inputs (written by the test): <tmp>/standin_smpl.npz (the open body remeshed to 6,890 vertices,
rigged with SMPL-FBX bone names), <tmp>/standin_smplx.npz (another anny phenotype, remeshed,
SMPL-X names), <tmp>/standins.json (bone names), <tmp>/motion.npz (an AMASS-style pose file).
"""
import json
import os
import sys

import bpy
import numpy as np

import _bl

tmp = sys.argv[-1]
_bl.enable()
_bl.clean_scene()
scn = bpy.context.scene
scn.render.fps = 30
N = 10
core_body = _bl.addon("core.body")
geometry = _bl.addon("core.geometry")
dresser = _bl.addon("blender.io.dresser")
rigging = _bl.addon("blender.io.body")
state = _bl.addon("blender.io.state")
names = json.load(open(os.path.join(tmp, "standins.json")))

assert bpy.ops.cape.add_body() == {"FINISHED"}
ref = bpy.context.view_layer.objects.active
ref_arm = ref.parent
bundle = state.bundle_for(ref)
rigs = {"ref": (ref, ref_arm)}
for key in ("smpl", "smplx"):
    body = core_body.Body.load(os.path.join(tmp, f"standin_{key}.npz"))
    obj, arm = rigging.create_rigged_body(bpy.context, body, names[key], f"{key} stand-in")
    rigs[key] = (obj, arm)
    assert {b.name for b in arm.data.bones} == set(names[key])

# ---- the pose file drives all three armatures (SMPL, SMPL-FBX and SMPL-X names)
motion = os.path.join(tmp, "motion.npz")
poses = np.load(motion)["poses"][:N, :72]
for key, (obj, arm) in rigs.items():
    _bl.activate(arm)
    r = bpy.ops.cape.import_pose(filepath=motion, frame_start=1)
    assert r == {"FINISHED"}, r
# bad pose files: one clear message, nothing changed
_bl.activate(rigs["smpl"][1])
arm = rigs["smpl"][1]
before = _bl.fcurves_of(arm)
d = dict(np.load(motion))
for label, edit, fragment in [
    ("nokey", lambda d: d.pop("poses"), "no 'poses' array"),
    ("narrow", lambda d: d.__setitem__("poses", d["poses"][:, :60]), "must be (frames, ≥72)"),
    ("nan", lambda d: d["poses"].__setitem__((3, 5), np.nan), "NaN"),
    ("trans", lambda d: d.__setitem__("trans", d["trans"][:4]), "'trans' must be"),
]:
    dd = {k: v.copy() for k, v in d.items()}
    edit(dd)
    p = os.path.join(tmp, f"bad_{label}.npz")
    np.savez(p, **dd)
    _bl.expect_error(bpy.ops.cape.import_pose, fragment, filepath=p)
    assert _bl.fcurves_of(arm) == before, label
with open(os.path.join(tmp, "garbage.npz"), "wb") as fh:
    fh.write(b"this is not an npz file")
_bl.expect_error(bpy.ops.cape.import_pose, "not a readable .npz", filepath=os.path.join(tmp, "garbage.npz"))

# ---- dress: the stand-ins need the fit (the Dress step refuses without it, offers it in the UI)
for key in ("smpl", "smplx"):
    obj = rigs[key][0]
    _bl.activate(obj)
    before = _bl.snapshot(obj)
    _bl.expect_error(bpy.ops.cape.dress, "has another topology than the bundle's body")
    _bl.assert_same(before, _bl.snapshot(obj), "dress refused")
    assert bpy.ops.cape.fit() == {"FINISHED"}
    info = json.loads(obj.cape.fit_info)
    print(key, "fit:", {k: info[k] for k in ("vertices", "invalid", "too_far", "normals_disagree", "no_clothing_region")})
    assert info["too_far"] + info["normals_disagree"] < 0.05 * info["vertices"], info
_bl.activate(ref)
assert bpy.ops.cape.dress() == {"FINISHED"}
_bl.expect_error(bpy.ops.cape.fit, "already has the bundle body's topology")

# same joint rotations as the open body, from every armature (1e-5)
want = core_body.pose_features(bundle.body.smpl_pose_to_rotmats(poses))
for key, (obj, arm) in rigs.items():
    dr, a = dresser.make_dresser(obj)
    got = []
    for f in range(1, N + 1):
        scn.frame_set(f)
        got.append(dr.pose_features(dresser.current_pose(dr, a))[0])
    err = np.abs(np.stack(got) - want).max()
    print(key, "joint rotation error", err)
    assert err < 1e-5, (key, err)

# ---- bake all three; compare per frame
for key, (obj, arm) in rigs.items():
    _bl.activate(obj)
    assert bpy.ops.cape.bake(frame_start=1, frame_end=N) == {"FINISHED"}
faces_ref = np.array([p.vertices[:] for p in ref.data.polygons])
worst_mean, inside_max, lbs_err = 0.0, 0.0, 0.0
objB = rigs["smplx"][0]
dB, _ = dresser.cached_dresser(objB)
assert dB.skin is not None and dB.skin.n_bones == len(names["smplx"])
facesB = np.array([p.vertices[:] for p in objB.data.polygons])
for f in range(1, N + 1):
    scn.frame_set(f)
    R = _bl.evaluated_world(ref)
    A_obj = rigs["smpl"][0]
    A = _bl.evaluated_world(A_obj)
    offA = _bl.offsets(A_obj, f"CAPE_bake_{f}")
    clothed = np.linalg.norm(offA, axis=1) > 1e-3
    _, _, dist = geometry.closest_points_on_mesh(A[clothed], R, faces_ref)
    worst_mean = max(worst_mean, float(dist.mean()))
    # the other body: clothed vertices must not go inside its own skin
    dressedB = _bl.evaluated_world(objB)
    bareB = _bl.evaluated_world_bare(objB)
    # Keep Outside's skinning reproduces Blender's Armature modifier on this rig
    mine = dB.skin.pose(dresser.current_pose(dB, rigs["smplx"][1])[:, dB.skin_slots])[0]
    mine = mine @ np.array(objB.matrix_world)[:3, :3].T + np.array(objB.matrix_world)[:3, 3]
    lbs_err = max(lbs_err, float(np.abs(mine - bareB).max()))
    nB = geometry.vertex_normals(bareB, facesB)
    offB = dressedB - bareB
    clothedB = np.linalg.norm(offB, axis=1) > 1e-3
    inside = ((offB * nB).sum(1) < -1e-3) & clothedB
    inside_max = max(inside_max, float(inside.sum() / max(clothedB.sum(), 1)))
print(f"remeshed vs direct: worst per-frame mean distance {1000 * worst_mean:.3f} mm; other body inside fraction {100 * inside_max:.3f} %")
print(f"skinning vs Blender's Armature modifier: {lbs_err:.2e}")
assert lbs_err < 1e-5, lbs_err
assert clothed.sum() > 500
assert worst_mean < 2e-3, worst_mean
# checked by test_extension.test_second_body_dressed_without_cloth_inside_its_skin (trained bundles)
with open(os.path.join(tmp, "inside.json"), "w") as fh:
    json.dump({"inside_max": inside_max, "trained": bool(bundle.trained)}, fh)
# the fit and the settings survive save and reload; clear removes the fit too
path = os.path.join(tmp, "standins.blend")
bpy.ops.wm.save_as_mainfile(filepath=path)
bpy.ops.wm.open_mainfile(filepath=path)
_bl.enable()
objA = bpy.data.objects["smpl stand-in"]
assert dresser.make_dresser(objA)[0].fit is not None
_bl.activate(objA)
assert bpy.ops.cape.clear() == {"FINISHED"}
assert objA.data.shape_keys is None and "cape_fit_tri" not in objA.data.attributes and not objA.cape.fit_info
print("OTHER TOPOLOGY OK")
