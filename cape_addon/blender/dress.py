"""Orchestration between Blender objects and the pure core, by job: the Dresser and its
settings (:mod:`.dresser`), the live preview (:mod:`.preview`), baking and Alembic
(:mod:`.bake`), clearing and encoding (:mod:`.encode`), adding a body (:mod:`.body`).
This module gathers their public names for scripts (``addon_module(bpy, "blender.dress")``)."""
from __future__ import annotations

__all__ = [
    "auto_bone_map", "required_joints", "DressError", "check_bone_map", "BakeJob", "alembic_target", "bake",
    "export_alembic", "export_usd", "add_body", "create_rigged_body", "demo_scene", "USER_ERRORS", "bone_map_dict", "cached_dresser",
    "current_pose", "decode_frames", "detect_bone_map", "forget_dressers", "make_dresser", "outfit_vector", "quietly",
    "resolve_bone_map", "set_bone_map", "set_z", "settings_signature", "z_vector", "clear", "encode_from", "dress",
    "frame_changed", "has_preview", "mute_bake", "on_live_changed", "on_seed_changed", "on_setting_changed",
    "refresh_preview", "remove_preview", "restore_after_save", "set_live", "split_garments", "store_for_save",
]

from ..core.bonemap import auto_bone_map, required_joints
from ..core.dressing import DressError, check_bone_map
from .bake import BakeJob, alembic_target, bake, export_alembic, export_usd
from .body import add_body, create_rigged_body, demo_scene
from .dresser import (
    USER_ERRORS, bone_map_dict, cached_dresser, current_pose, decode_frames, detect_bone_map, forget_dressers,
    make_dresser, outfit_vector, quietly, resolve_bone_map, set_bone_map, set_z, settings_signature, z_vector,
)
from .encode import clear, encode_from
from .preview import (
    dress, frame_changed, has_preview, mute_bake, on_live_changed, on_seed_changed, on_setting_changed, refresh_preview,
    remove_preview, restore_after_save, set_live, split_garments, store_for_save,
)
