"""Small differences between the Blender versions the extension supports (4.2 → 5.x)."""
from __future__ import annotations

import bpy


def key_fcurves(key, create: bool = False):
    """The F-curve collection animating a shape-key datablock (``Key``), or None.

    Blender 4.4+ stores animation in slotted (layered) actions; earlier versions in
    ``action.fcurves``. With ``create`` an action (and slot) is made when the Key has none;
    returns (fcurves, action, created_action).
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
            slot = action.slots.new(id_type="KEY", name=key.name)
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
            slot = action.slots.new(id_type="KEY", name=key.name)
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
