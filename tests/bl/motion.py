"""The motion window in Blender: with a bundle that has a motion input, each frame's clothing is a
function of the action over its window. Scrubbing backwards gives what playing forwards gave, a
bake equals the live preview, an earlier keyframe changes exactly the frames whose window holds
it, Dynamics 0 is the pose-only model, and a rig whose action is not its pose (a constraint)
falls back: the preview to Dynamics 0 with a note, the bake to setting the window's frames."""
import sys

import bpy
import numpy as np

import _bl

obj, arm = _bl.dressed_body(sys.argv[1], 60)
scn = bpy.context.scene
assert obj.cape.live and obj.cape.dynamics == 1.0


def preview(f):
    scn.frame_set(f)
    return _bl.offsets(obj, "CAPE_preview").copy()


forward = {f: preview(f) for f in range(1, 51)}
assert obj.cape.motion_status == "", obj.cape.motion_status
backward = {f: preview(f) for f in range(50, 0, -1)}
for f in forward:
    assert np.array_equal(forward[f], backward[f]), f"frame {f}: scrubbing backwards differs from playing forwards"
assert np.array_equal(preview(33), forward[33]) and np.array_equal(preview(12), forward[12])  # random jumps
print("SCRUB OK")

# the motion matters, and Dynamics scales it (0: the pose-only model)
obj.cape.dynamics = 0.0
static = {f: preview(f) for f in (12, 25, 40)}
assert np.abs(static[25] - forward[25]).max() > 1e-3, "the motion window changes nothing"
obj.cape.keep_outside = False  # (Keep Outside clamps the sum: the linearity shows without it)
raw = {a: (setattr(obj.cape, "dynamics", a), preview(25))[1] for a in (0.0, 1.0, 2.0)}
np.testing.assert_allclose(raw[2.0] - raw[0.0], 2 * (raw[1.0] - raw[0.0]), atol=2e-6)
obj.cape.keep_outside = True
obj.cape.dynamics = 1.0
assert np.array_equal(preview(25), forward[25])
print("DYNAMICS OK")

elbow = next(it.bone for it in obj.cape.bone_map if it.joint == "L_Elbow")

# the bake equals the live preview
assert bpy.ops.cape.bake(frame_start=20, frame_end=30) == {"FINISHED"}
for f in (20, 25, 30):
    d = np.abs(_bl.offsets(obj, f"CAPE_bake_{f}") - forward[f]).max()
    assert d < 1e-5, f"frame {f}: bake {d * 1000:.4f} mm from the live preview"
print("BAKE OK")

# a constraint (one that changes nothing) makes the action not the pose: the preview falls back
# to Dynamics 0 and says so; the bake sets the window's frames and still equals the preview's motion
c = arm.pose.bones[elbow].constraints.new("LIMIT_ROTATION")
obj.cape.live = True
p = preview(25)
assert "constraints" in obj.cape.motion_status, obj.cape.motion_status
assert np.abs(p - static[25]).max() < 1e-5, "the fallback preview is not Dynamics 0"  # (the constraint rounds the pose)
assert bpy.ops.cape.bake(frame_start=20, frame_end=30) == {"FINISHED"}
for f in (20, 25, 30):
    d = np.abs(_bl.offsets(obj, f"CAPE_bake_{f}") - forward[f]).max()
    assert d < 1e-5, f"frame {f}: the bake through frame changes is {d * 1000:.4f} mm from the action's"
arm.pose.bones[elbow].constraints.remove(c)
print("FALLBACK OK")

# a changed earlier keyframe changes the frames whose window holds it, and no others
obj.cape.live = True
compat = _bl.addon("blender.io.compat")
fcurves, _, _ = compat.key_fcurves(arm, id_type="OBJECT")
fc = fcurves.find(f'pose.bones["{elbow}"].rotation_quaternion', index=1)
kp = next(k for k in fc.keyframe_points if abs(k.co[0] - 15) < 1e-6)
saved = kp.co[1]
kp.co[1] = saved + 0.4  # (its handles are automatic: update() moves them along)
fc.update()
bundle = _bl.addon("blender.io.state").bundle_for(obj)
back = bundle.motion.frames_back(24.0)
# (a frame decoded again, on the spot or ahead by the worker, may differ by float rounding:
# 1e-6 m is far below what a keyframe's 0.4 rad gives and far above the rounding)
changed = {f: np.abs(preview(f) - forward[f]).max() > 1e-6 for f in range(1, 51)}
# the curve moved between its neighbouring keys (14, 16): frames 14 .. 16 + back read it
expect = {f: 14 <= f <= 16 + back for f in changed}
wrong = [f for f in changed if f not in (14, 16, 16 + back) and changed[f] != expect[f]]
assert not wrong, f"frames changed against their window: {wrong} (changed: {[f for f in changed if changed[f]]})"
assert changed[25] and not changed[40] and not changed[10]
obj.cape.dynamics = 0.0
assert np.abs(preview(25) - static[25]).max() < 1e-6, "at Dynamics 0 a keyframe outside the frame changed it"
obj.cape.dynamics = 1.0
kp.co[1] = saved
fc.update()
print("KEYFRAME OK")

