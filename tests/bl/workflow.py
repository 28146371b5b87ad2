"""Add body, animate, dress, resample, switch outfit, live preview, bake 24 frames, Alembic
round trip, save; clear restores the original exactly."""
import json
import os
import sys
import threading

import bpy
import numpy as np

import _bl

out = sys.argv[-1]
_bl.enable()
_bl.clean_scene()
scn = bpy.context.scene
obj, arm = _bl.add_body_with_motion(24)
before = _bl.snapshot(obj)
assert obj.data.shape_keys is None
assert len(obj.data.vertices) == 13718 and obj.modifiers[0].type == "ARMATURE" and obj.parent == arm
assert {b.name for b in arm.data.bones} == set(_bl.addon("core.body").SMPL_JOINT_NAMES)

runtime = _bl.addon("core.runtime")
geometry = _bl.addon("core.geometry")
calls = []
orig_decode = runtime.Decoder.decode


def counting_decode(self, *a, **k):
    if threading.current_thread() is threading.main_thread():  # Blender's thread (not decode-ahead's worker)
        calls.append(1)
    return orig_decode(self, *a, **k)


runtime.Decoder.decode = counting_decode

# ---- dress at frame 5
scn.frame_set(5)
_bl.activate(obj)
obj.cape.seed = 1  # not dressed yet: no decode, z drawn
assert len(calls) == 0
assert bpy.ops.cape.dress() == {"FINISHED"}
assert len(calls) == 2, calls  # the frame's pose, and the rest pose for the garment split (materials)
kbs = obj.data.shape_keys.key_blocks
assert [k.name for k in kbs] == ["Basis", "CAPE_preview"] and obj.cape.live
A = _bl.offsets(obj, "CAPE_preview")
assert np.isfinite(A).all() and np.abs(A).max() > 1e-3

# ---- resample: other seed differs, same seed repeats; one decode per change
calls.clear()
assert bpy.ops.cape.resample(seed=2) == {"FINISHED"}
assert len(calls) == 1, calls
B = _bl.offsets(obj, "CAPE_preview")
assert np.abs(B - A).max() > 1e-3
bpy.ops.cape.resample(seed=1)
np.testing.assert_array_equal(_bl.offsets(obj, "CAPE_preview"), A)
z1 = np.array([it.value for it in obj.cape.z])
np.testing.assert_array_equal(z1, runtime.sample_z(1, len(z1)))

# ---- outfit switch
calls.clear()
assert obj.cape.outfit == "shortlong"
obj.cape.outfit = "longlong"
assert len(calls) == 1
C = _bl.offsets(obj, "CAPE_preview")
assert np.abs(C - A).max() > 1e-3
obj.cape.outfit = "shortlong"
np.testing.assert_array_equal(_bl.offsets(obj, "CAPE_preview"), A)

# ---- strength scales the offsets
obj.cape.strength = 0.5
np.testing.assert_allclose(_bl.offsets(obj, "CAPE_preview"), 0.5 * A, atol=2e-6)
obj.cape.strength = 1.0

# ---- Keep Outside Body off gives the network's raw offsets: some go inwards, the kept ones do not
calls.clear()
obj.cape.keep_outside = False
assert len(calls) == 1
raw = _bl.offsets(obj, "CAPE_preview")
nrm = geometry.vertex_normals(np.array([v.co for v in obj.data.vertices]), np.array([p.vertices[:] for p in obj.data.polygons]))
assert (np.einsum("vk,vk->v", raw, nrm) < -1e-4).any() and (np.einsum("vk,vk->v", A, nrm) > -1e-5).all()
obj.cape.keep_outside = True
np.testing.assert_array_equal(_bl.offsets(obj, "CAPE_preview"), A)

# ---- z edited by hand in the Advanced panel
obj.cape.z[0].value = obj.cape.z[0].value + 1.0
assert np.abs(_bl.offsets(obj, "CAPE_preview") - A).max() > 1e-4
obj.cape.seed = 1  # back to the seed's z

# ---- live preview follows frame_set, and equals a decode of the motion's own SMPL pose
calls.clear()
scn.frame_set(10)
assert len(calls) <= 1, calls  # decoded now, or already ahead by decode-ahead's worker after Dress
L10 = _bl.offsets(obj, "CAPE_preview")
assert np.abs(L10 - A).max() > 1e-4
state = _bl.addon("blender.io.state")
body_mod = _bl.addon("core.body")
motion = _bl.addon("core.motion")
bundle = state.bundle_for(obj)
P, transl = motion.demo_motion(24, fps=24)
# frames 1..10 (the window before frame 1: the first pose held, as the action's F-curves extrapolate)
R = bundle.body.smpl_pose_to_rotmats(P[:10])
inp = _bl.addon("core.conditioning").condition_sequence(bundle, R, transl[:10] @ bundle.body.smpl_to_body.T, 24.0, frames=[9])
np.testing.assert_array_equal(inp["pose"], body_mod.pose_features(R[9:10]))
want = runtime.Decoder(bundle).decode(runtime.sample_z(1, bundle.latent_size), inp["pose"], runtime.outfit_one_hot(bundle, "shortlong"),
                                      motion=inp.get("motion"), dynamics=1.0)
obj.cape.keep_outside = False  # the network's own output: exactly the decode of that pose
err = np.abs(want[0] - _bl.offsets(obj, "CAPE_preview")).max()
assert err < 2e-5, f"live preview differs from decoding the SMPL pose (and its motion window) directly by {err}"
obj.cape.keep_outside = True
np.testing.assert_array_equal(_bl.offsets(obj, "CAPE_preview"), L10)
# Keep Outside: the rest-pose step, then the posed-frame step, which moves only a few vertices ...
rest_kept = _bl.addon("core.dressing").clamp_outside(want, bundle.body.normals)[0]
moved = np.linalg.norm(L10 - rest_kept, axis=1) > 1e-6
assert 0 < moved.mean() < 0.05, moved.mean()
# ... and leaves no clothed vertex behind the posed skin (Blender's own Armature modifier result)
bare = _bl.evaluated_world_bare(obj)
off = _bl.evaluated_world(obj) - bare
n_posed = geometry.vertex_normals(bare, np.array([p.vertices[:] for p in obj.data.polygons]))
clothed = np.linalg.norm(off, axis=1) > 1e-3
inside = ((off * n_posed).sum(1) < -1e-4) & clothed
assert inside.sum() == 0 and clothed.sum() > 1000, (inside.sum(), clothed.sum())
scn.frame_set(5)
np.testing.assert_allclose(_bl.offsets(obj, "CAPE_preview"), A, atol=1e-6)

# ---- bake 24 frames (replaces the preview)
assert bpy.ops.cape.bake(frame_start=1, frame_end=24) == {"FINISHED"}
names = [k.name for k in obj.data.shape_keys.key_blocks]
assert names == ["Basis"] + [f"CAPE_bake_{f}" for f in range(1, 25)], names
assert not obj.cape.live and obj.cape.baked and (obj.cape.baked_start, obj.cape.baked_end) == (1, 24)
assert scn.frame_current == 5  # the bake put the frame back
np.testing.assert_allclose(_bl.offsets(obj, "CAPE_bake_10"), L10, atol=1e-6)
np.testing.assert_allclose(_bl.offsets(obj, "CAPE_bake_5"), A, atol=1e-6)
for f in range(0, 27):
    scn.frame_set(f)
    on = [k.name for k in obj.data.shape_keys.key_blocks[1:] if k.value != 0.0]
    assert on == ([f"CAPE_bake_{f}"] if 1 <= f <= 24 else []), (f, on)
    assert all(k.value in (0.0, 1.0) for k in obj.data.shape_keys.key_blocks[1:])
# the clothed mesh is posed by the armature: dressed - undressed evaluated mesh differs
scn.frame_set(12)
dressed = _bl.evaluated_world(obj)
undressed = _bl.evaluated_world_bare(obj)
assert np.abs(dressed - undressed).max() > 1e-3

# ---- Alembic: export, re-import, compare every vertex on every frame
abc = os.path.join(out, "workflow.abc")
obj.cape.alembic_path = abc
assert bpy.ops.cape.export_alembic() == {"FINISHED"}
assert os.path.getsize(abc) > 100000
# the panel's default path in a file never saved means the home folder, not the process's folder
assert not bpy.data.filepath
assert _bl.addon("blender.bake.export").alembic_target("//cape_dressed.abc") == os.path.join(os.path.expanduser("~"), "cape_dressed.abc")
ref = {}
for f in range(1, 25):
    scn.frame_set(f)
    ref[f] = _bl.evaluated_world(obj)
existing = set(bpy.data.objects)
existing_meshes = set(bpy.data.meshes)
bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
imported = [o for o in bpy.data.objects if o not in existing and o.type == "MESH"]
assert len(imported) == 1, imported
imp = imported[0]
worst = 0.0
for f in range(1, 25):
    scn.frame_set(f)
    got = _bl.evaluated_world(imp)
    assert got.shape == ref[f].shape
    worst = max(worst, float(np.abs(got - ref[f]).max()))
assert worst < 1e-5, f"Alembic differs from the dressed mesh by {worst} m"
assert np.abs(ref[3] - ref[20]).max() > 0.05  # it really is animated
for o in [o for o in bpy.data.objects if o not in existing]:
    bpy.data.objects.remove(o)
for m in [m for m in bpy.data.meshes if m not in existing_meshes]:
    bpy.data.meshes.remove(m)

# ---- with the live preview on (at other settings), the export still writes the bake
obj.cape.strength = 0.5  # baked at 1
obj.cape.live = True
scn.frame_set(12)
assert np.abs(_bl.evaluated_world(obj) - ref[12]).max() > 5e-3  # the preview shows, not the bake
kbs = obj.data.shape_keys.key_blocks
showing = {k.name: k.mute for k in kbs}
abc_live = os.path.join(out, "workflow_live.abc")
obj.cape.alembic_path = abc_live
_bl.activate(obj)
assert bpy.ops.cape.export_alembic() == {"FINISHED"}
bpy.ops.wm.alembic_import(filepath=abc_live, as_background_job=False)
(imp,) = [o for o in bpy.data.objects if o not in existing and o.type == "MESH"]
for f in (1, 12, 24):
    scn.frame_set(f)
    worst = float(np.abs(_bl.evaluated_world(imp) - ref[f]).max())
    assert worst < 1e-5, f"with the live preview on, the Alembic of frame {f} is not the bake ({worst} m)"
assert obj.cape.live and {k.name: k.mute for k in kbs} == showing  # the preview shows again, the bake muted
for o in [o for o in bpy.data.objects if o not in existing]:
    bpy.data.objects.remove(o)
for m in [m for m in bpy.data.meshes if m not in existing_meshes]:
    bpy.data.meshes.remove(m)
obj.cape.live = False
obj.cape.strength = 1.0
obj.cape.alembic_path = abc
assert [k.name for k in kbs if k.mute] == [] and "CAPE_preview" not in kbs

# ---- save for the reload scenario
scn.frame_set(7)
np.save(os.path.join(out, "frame7.npy"), _bl.evaluated_world(obj))
expect = {"seed": obj.cape.seed, "outfit": obj.cape.outfit, "z": [it.value for it in obj.cape.z],
          "strength": obj.cape.strength, "bones": [(b.joint, b.bone) for b in obj.cape.bone_map]}
with open(os.path.join(out, "expect.json"), "w") as fh:
    json.dump(expect, fh)
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "workflow.blend"))

# ---- clear restores the original exactly
_bl.activate(obj)
scn.frame_set(1)
assert bpy.ops.cape.clear() == {"FINISHED"}
after = _bl.snapshot(obj)
for k in ("settings",):  # settings (seed, z, ...) are kept on purpose; the mesh is restored
    after.pop(k), before.pop(k)
after["frame"] = before["frame"] = 0
_bl.assert_same(before, after, "clear")
assert obj.data.shape_keys is None
print("WORKFLOW OK")
