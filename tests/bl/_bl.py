"""Helpers for the headless-Blender scenarios (run inside a bpy subprocess, see test_extension.py).

Each scenario is a script: it enables the *installed* extension from the temporary user
repository (BLENDER_USER_RESOURCES), drives it through operators as a user or a pipeline would,
and asserts. A failing assert exits non-zero with the traceback.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import sys

import bpy
import numpy as np

EXT = "bl_ext.user_default.cape_clothing"


def enable():
    """Enable the installed extension; check it really is the installed copy."""
    import addon_utils

    addon_utils.enable(EXT, default_set=True)
    assert getattr(bpy.types, "CAPE_OT_bake", None) is not None, "extension did not register"
    mod = sys.modules[EXT]
    user = os.environ["BLENDER_USER_RESOURCES"]
    assert os.path.realpath(mod.__file__).startswith(os.path.realpath(user)), mod.__file__
    return mod


def addon(name: str):
    return importlib.import_module(f"{EXT}.{name}")


def clean_scene():
    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.armatures, bpy.data.actions):
        for item in list(coll):
            coll.remove(item)
    scn = bpy.context.scene
    scn.render.fps = 24
    scn.frame_start, scn.frame_end = 1, 250
    scn.frame_set(1)


def add_body_with_motion(n_frames: int = 24, start: int = 1, name: str | None = None):
    """Add Body through the operator and key the built-in demo motion on it."""
    r = bpy.ops.cape.add_body()
    assert r == {"FINISHED"}, r
    obj = bpy.context.view_layer.objects.active
    arm = obj.parent
    if name:
        obj.name, arm.name = name, name + " Armature"
    key_motion(obj, arm, n_frames, start)
    return obj, arm


def key_motion(obj, arm, n_frames=24, start=1):
    bundle = addon("blender.io.state").bundle_for(obj, networks=False)
    return addon("blender.io.animate").key_demo_motion(obj, arm, bundle, n_frames, fps=24, frame_start=start)


def activate(obj):
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(False)
    obj.select_set(True)
    vl.objects.active = obj


def coords(kb) -> np.ndarray:
    co = np.empty(len(kb.data) * 3, np.float32)
    kb.data.foreach_get("co", co)
    return co.reshape(-1, 3)


def offsets(obj, name: str) -> np.ndarray:
    kbs = obj.data.shape_keys.key_blocks
    return coords(kbs[name]) - coords(kbs[0])


def evaluated_world(obj) -> np.ndarray:
    return addon("blender.io.scene").evaluated_world(obj)


def evaluated_world_bare(obj) -> np.ndarray:
    """The evaluated world coordinates with every shape key but the Basis muted (then unmuted)."""
    keys = obj.data.shape_keys.key_blocks[1:]
    for kb in keys:
        kb.mute = True
    try:
        return evaluated_world(obj)
    finally:
        for kb in keys:
            kb.mute = False


def _h(a) -> str:
    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def fcurves_of(id_block):
    adt = getattr(id_block, "animation_data", None)
    if adt is None or adt.action is None:
        return []
    act = adt.action
    if hasattr(act, "layers"):
        from bpy_extras import anim_utils

        bag = anim_utils.action_get_channelbag_for_slot(act, adt.action_slot)
        fcs = list(bag.fcurves) if bag else []
    else:
        fcs = list(act.fcurves)
    out = []
    for fc in fcs:
        co = np.empty(len(fc.keyframe_points) * 2, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out.append((fc.data_path, fc.array_index, _h(co)))
    return sorted(out)


def snapshot(obj) -> dict:
    """Everything about a mesh object a CAPE operation could change."""
    me = obj.data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    snap = {
        "name": obj.name, "data": me.name, "vertices": _h(co), "n_polygons": len(me.polygons),
        "modifiers": [(m.name, m.type) for m in obj.modifiers], "vertex_groups": [g.name for g in obj.vertex_groups],
        "matrix": _h(np.array(obj.matrix_world)), "frame": bpy.context.scene.frame_current,
        "actions": sorted(a.name for a in bpy.data.actions), "meshes": len(bpy.data.meshes),
        "objects": sorted(o.name for o in bpy.data.objects),
    }
    mi = np.zeros(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", mi)
    snap["materials"] = [m.name if m else None for m in me.materials]
    snap["material_index"] = _h(mi)
    snap["attributes"] = sorted(a.name for a in me.attributes)
    keys = me.shape_keys
    if keys is None:
        snap["keys"] = None
    else:
        snap["keys"] = [(kb.name, kb.value, kb.mute, kb.relative_key.name, _h(coords(kb))) for kb in keys.key_blocks]
        snap["key_fcurves"] = fcurves_of(keys)
    s = obj.cape
    snap["settings"] = (s.outfit, s.seed, _h(np.array([z.value for z in s.z], np.float32)), s.strength, s.live, s.baked,
                        s.baked_start, s.baked_end, tuple((b.joint, b.bone) for b in s.bone_map), s.bundle_path)
    return snap


def assert_same(a: dict, b: dict, what: str):
    diff = {k: (a.get(k), b.get(k)) for k in set(a) | set(b) if a.get(k) != b.get(k)}
    assert not diff, f"{what}: changed {sorted(diff)}: {str(diff)[:800]}"


def expect_error(fn, fragment: str, **kw) -> str:
    """Run an operator that must fail with an error report containing ``fragment``."""
    try:
        r = fn(**kw)
    except RuntimeError as exc:
        msg = str(exc)
        assert fragment in msg, f"expected {fragment!r} in {msg!r}"
        return msg
    raise AssertionError(f"{fn.idname_py()} succeeded ({r}); expected an error with {fragment!r}")


def dressed_body(bundle_dir: str, n_frames: int):
    """A fresh scene: Add Body with the demo motion over ``n_frames``, the bundle ``bundle_dir``,
    dressed at frame 1 (live preview on). Returns (mesh, armature)."""
    enable()
    clean_scene()
    obj, arm = add_body_with_motion(n_frames)
    obj.cape.bundle_path = bundle_dir
    activate(obj)
    bpy.context.scene.frame_set(1)
    assert bpy.ops.cape.dress() == {"FINISHED"}
    return obj, arm
