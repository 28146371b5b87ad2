"""Small differences between the Blender versions the extension supports (4.2 → 5.x)."""
from __future__ import annotations

import bpy


def key_fcurves(key, create: bool = False, id_type: str = "KEY"):
    """The F-curve collection animating a datablock (a shape-key ``Key`` by default; an object
    with ``id_type="OBJECT"``), or None.

    Blender 4.4+ stores animation in slotted (layered) actions; earlier versions in
    ``action.fcurves``. With ``create`` an action (and slot) is made when the datablock has
    none; returns (fcurves, action, created_action).
    """
    adt = key.animation_data
    if adt is None:
        if not create:
            return None, None, False
        adt = key.animation_data_create()
    created = False
    action = adt.action
    if action is None:
        if not create:
            return None, None, False
        action = bpy.data.actions.new(f"{key.name}_CAPE")
        created = True
        if hasattr(action, "slots"):
            slot = action.slots.new(id_type=id_type, name=key.name)
            adt.action = action
            adt.action_slot = slot
        else:
            adt.action = action
    if hasattr(action, "layers"):  # slotted actions
        from bpy_extras import anim_utils

        slot = adt.action_slot
        if slot is None:
            if not create:
                return None, action, created
            slot = action.slots.new(id_type=id_type, name=key.name)
            adt.action_slot = slot
        if create:
            bag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
        else:
            bag = anim_utils.action_get_channelbag_for_slot(action, slot)
        return (bag.fcurves if bag else None), action, created
    return action.fcurves, action, created


def action_is_empty(action) -> bool:
    if hasattr(action, "layers"):
        return all(len(cb.fcurves) == 0 for layer in action.layers for strip in layer.strips for cb in strip.channelbags)
    return len(action.fcurves) == 0


def new_fcurve(fcurves, data_path: str, index: int, group: str):
    """The F-curve ``data_path[index]`` of ``fcurves`` (:func:`key_fcurves`), made in the channel
    group ``group`` when missing (a channelbag's ``ensure`` from 4.4 on, the action's
    ``fcurves.new(..., action_group=)`` before)."""
    if hasattr(fcurves, "ensure"):
        return fcurves.ensure(data_path, index=index, group_name=group)
    fc = fcurves.find(data_path, index=index)
    return fc if fc is not None else fcurves.new(data_path, index=index, action_group=group)


def set_keys(fc, frames, values) -> None:
    """Key ``values`` (F,) at ``frames`` (F,) on the F-curve at once (keys already in that frame
    range are replaced), as ``keyframe_insert`` would one by one."""
    import numpy as np

    frames = np.asarray(frames, np.float32)
    lo, hi = float(frames.min()), float(frames.max())
    pts = fc.keyframe_points
    for p in [p for p in pts if lo <= p.co[0] <= hi][::-1]:
        pts.remove(p, fast=True)
    n0 = len(pts)
    pts.add(len(frames))
    co = np.empty(2 * len(pts), np.float32)
    pts.foreach_get("co", co)
    co[2 * n0:] = np.stack([frames, np.asarray(values, np.float32)], 1).ravel()
    pts.foreach_set("co", co)
    fc.update()


def key_points(kb):
    """A shape key's points as the fast collection: ``ShapeKey.points`` (typed, read and written
    as one buffer: 500× faster than ``data`` on a 13,718-vertex body, measured in 5.0), else
    ``data`` (older Blenders)."""
    return kb.points if hasattr(kb, "points") else kb.data


def positions(mesh):
    """``(collection, field)`` of a mesh's vertex positions: the ``position`` attribute (one
    buffer), else ``vertices.co``."""
    at = mesh.attributes.get("position")
    return (at.data, "vector") if at is not None and at.data_type == "FLOAT_VECTOR" else (mesh.vertices, "co")

