"""The live preview's frame cache: a frame played again is not decoded again and is exactly what
the first pass showed; no change ever leaves a frame showing an old result. Each change below is
made after the frame was cached, and the frame must then equal a fresh decode (cache off)."""
import sys

import bpy
import numpy as np

import _bl

obj, arm = _bl.dressed_body(sys.argv[1], 40)
scn = bpy.context.scene
state = _bl.addon("blender.io.state")
cache = state.frame_cache()
prefs = bpy.context.preferences.addons[_bl.EXT].preferences
assert prefs.cache_mb == state.DEFAULT_CACHE_MB and cache.cap == prefs.cache_mb * 2**20


def preview(f):
    scn.frame_set(f)
    return _bl.offsets(obj, "CAPE_preview").copy()


def fresh(f):
    """The frame decoded with the cache off."""
    prefs.cache_mb = 0
    try:
        return preview(f)
    finally:
        prefs.cache_mb = state.DEFAULT_CACHE_MB


# decode-ahead: Dress (at frame 1) queued the frames ahead on the worker; playing them decodes
# nothing on the main thread, and each is the frame decoded on the spot (to float rounding: the
# worker reads the pose from the F-curves, the spot decode from the depsgraph)
ahead = _bl.addon("blender.preview.ahead")
view = _bl.addon("blender.preview.preview")
assert ahead.pending() > 0, "Dress queued nothing ahead"
ahead.wait()
spot = view.decode_frames
calls = []
view.decode_frames = lambda *a, **k: calls.append(scn.frame_current) or spot(*a, **k)
try:
    played = {f: preview(f) for f in range(2, 2 + ahead.AHEAD_FRAMES)}
finally:
    view.decode_frames = spot
assert calls == [], f"frames {calls} were decoded on the main thread"
for f in (2, 9, 17, 1 + ahead.AHEAD_FRAMES):
    assert np.abs(played[f] - fresh(f)).max() < 1e-5, f
print("DECODE AHEAD OK")
cache.clear()
scn.frame_set(1)
ahead.wait()
first = {f: preview(f) for f in range(1, 31)}
h0, m0 = cache.hits, cache.misses
second = {f: preview(f) for f in range(30, 0, -1)}
assert cache.hits - h0 == 30 and cache.misses == m0, (cache.hits - h0, cache.misses - m0)
assert all(np.array_equal(first[f], second[f]) for f in first)
assert len(cache) >= 30 and cache.nbytes >= 30 * len(obj.data.vertices) * 12
print(f"CACHE HITS OK ({cache.nbytes / 2**20 / len(cache) * 100:.1f} MB per 100 frames)")


def check(name, change, f=20):
    before = preview(f)  # cached now
    change()
    got = preview(f)
    assert not np.array_equal(got, before), f"{name}: the change changed nothing (the check cannot tell)"
    ref = fresh(f)
    assert np.array_equal(got, ref), f"{name}: frame {f} shows a stale result ({np.abs(got - ref).max() * 1000:.3f} mm off)"
    print(f"FRESH AFTER {name} OK")


compat = _bl.addon("blender.io.compat")
elbow = next(it.bone for it in obj.cape.bone_map if it.joint == "L_Elbow")
fcurves, _, _ = compat.key_fcurves(arm, id_type="OBJECT")


def edit_key(frame, bone=elbow, delta=0.4):
    fc = fcurves.find(f'pose.bones["{bone}"].rotation_quaternion', index=1)
    kp = next(k for k in fc.keyframe_points if abs(k.co[0] - frame) < 1e-6)
    kp.co[1] += delta
    fc.update()


check("an earlier keyframe", lambda: edit_key(14))  # in frame 20's window only
check("the current keyframe", lambda: edit_key(20))
check("the bone map", lambda: setattr(next(it for it in obj.cape.bone_map if it.joint == "L_Knee"), "bone",
                                      next(it.bone for it in obj.cape.bone_map if it.joint == "R_Knee")))
check("the outfit", lambda: setattr(obj.cape, "outfit", "longlong" if obj.cape.outfit != "longlong" else "shortshort"))
check("the seed", lambda: setattr(obj.cape, "seed", obj.cape.seed + 7))
check("a z component", lambda: setattr(obj.cape.z[0], "value", obj.cape.z[0].value + 1.0))
check("the strength", lambda: setattr(obj.cape, "strength", 0.5))
check("the dynamics", lambda: setattr(obj.cape, "dynamics", 2.0))
check("the frame rate", lambda: setattr(scn.render, "fps", 24 if scn.render.fps != 24 else 30))  # the window's
check("keep outside", lambda: setattr(obj.cape, "keep_outside", not obj.cape.keep_outside))
check("the bundle", lambda: setattr(obj.cape, "bundle_path", state.default_bundle_dir()))
check("the rest position shown", lambda: setattr(arm.data, "pose_position", "REST"))
check("the pose position again", lambda: setattr(arm.data, "pose_position", "POSE"))

# frames the worker decoded before a keyframe edit are never shown after it
scn.frame_set(1)
ahead.wait()
scn.frame_set(2)  # takes the worker's frames into the cache
old = {f: preview(f) for f in range(12, 19)}
scn.frame_set(1)
ahead.wait()
edit_key(14, delta=-0.5)
for f in range(12, 19):
    got = preview(f)
    assert np.abs(got - fresh(f)).max() < 1e-5, f"frame {f} stale after a keyframe edit"
    if f == 14:  # the keyed frame's own pose changed (the check can tell)
        assert np.abs(got - old[f]).max() > 1e-4, f"frame {f} did not change with its keyframe"
ahead.stop()
assert ahead.pending() == 0 and ahead._POOL is None
print("AHEAD FRESH AFTER A KEYFRAME OK")
