"""Settings stored on each dressed object (``Object.cape``); saved with the .blend file."""
import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ...core.dressing import MAX_FRAME, MAX_STRENGTH
from ...core.runtime import MAX_DYNAMICS
from ..io import state

_ENUM_ITEMS: dict = {}  # keep enum item lists alive (Blender reads them after the callback returns)


def _outfit_items(self, context):
    try:
        names = state.bundle_for(self.id_data, networks=False).outfits
    except Exception:
        names = []
    key = tuple(names)
    if key not in _ENUM_ITEMS:
        _ENUM_ITEMS[key] = [(n, n, f"Outfit type '{n}' (one-hot index {i})", i) for i, n in enumerate(names)] or [
            ("NONE", "(no valid bundle)", "The model bundle could not be loaded", 0)]
    return _ENUM_ITEMS[key]


def _changed(self, context):
    from ..preview import preview

    preview.on_setting_changed(self.id_data)


def _seed_changed(self, context):
    from ..preview import preview

    preview.on_seed_changed(self.id_data)


def _z_changed(self, context):
    from ..preview import preview

    preview.on_setting_changed(self.id_data)


def _live_changed(self, context):
    from ..preview import preview

    preview.on_live_changed(self.id_data)


def _is_mesh(self, obj):
    return obj.type == "MESH" and obj != self.id_data


class CAPE_BoneMapItem(bpy.types.PropertyGroup):
    joint: StringProperty(name="Joint", description="SMPL joint of the bundle")
    bone: StringProperty(name="Bone", description="Armature bone that drives this joint")


class CAPE_ZValue(bpy.types.PropertyGroup):
    value: FloatProperty(name="z", default=0.0, soft_min=-3.0, soft_max=3.0, update=_z_changed,
                         description="One component of the style code z (a sample of N(0, 1))")


class CAPE_ObjectSettings(bpy.types.PropertyGroup):
    bundle_path: StringProperty(
        name="Bundle Override", subtype="DIR_PATH", default="",
        description="Model bundle for this object only; empty uses the add-on preferences' bundle")
    bone_map: CollectionProperty(type=CAPE_BoneMapItem)
    outfit: EnumProperty(name="Outfit", items=_outfit_items, update=_changed,
                         description="Outfit type: upper garment sleeves, then lower garment legs")
    seed: IntProperty(name="Style Seed", default=0, min=0, update=_seed_changed,
                      description="Seed of the style code z ~ N(0, I); the same seed always gives the same clothing")
    z: CollectionProperty(type=CAPE_ZValue)
    strength: FloatProperty(name="Strength", default=1.0, min=0.0, max=MAX_STRENGTH, soft_max=2.0, update=_changed,
                            description="Scale of the clothing displacements (1: as generated)")
    dynamics: FloatProperty(name="Dynamics", default=1.0, min=0.0, max=MAX_DYNAMICS, update=_changed,
                            description="How much the clothing follows the motion of the last moments (swing, lag): "
                            "0 is the pose-only model, 1 as learned, 2 exaggerated. Only for models with a motion input")
    motion_status: StringProperty(default="", description="Why the live preview shows Dynamics 0 (empty: it shows the motion)")
    keep_outside: BoolProperty(name="Keep Outside Body", default=True, update=_changed,
                               description="Remove the inward part of the displacements so that no cloth vertex goes inside the body")
    live: BoolProperty(name="Live Preview", default=False, update=_live_changed,
                       description="Re-dress the preview shape key for the pose of every frame you go to")
    bake_start: IntProperty(name="Start", default=1, min=-MAX_FRAME, max=MAX_FRAME, description="First frame to bake")
    bake_end: IntProperty(name="End", default=24, min=-MAX_FRAME, max=MAX_FRAME, description="Last frame to bake")
    # bookkeeping of what the extension made (Clear undoes exactly this)
    baked: BoolProperty(default=False)
    baked_start: IntProperty(default=0)
    baked_end: IntProperty(default=-1)
    baked_settings: StringProperty(default="")
    created_basis: BoolProperty(default=False)
    created_action: StringProperty(default="")
    encode_source: PointerProperty(type=bpy.types.Object, poll=_is_mesh, name="Source",
                                   description="Clothed mesh of the same topology, in the rest pose")
    alembic_path: StringProperty(name="File", subtype="FILE_PATH", default="//cape_dressed.abc",
                                 description="Alembic file to write")
    usd_path: StringProperty(name="USD File", subtype="FILE_PATH", default="//cape_dressed.usdc",
                             description="USD file to write (.usd, .usdc or .usda)")
    status: StringProperty(default="", description="Last problem seen by the live preview")
    fit_info: StringProperty(default="", description="The stored fit to the bundle body (JSON), for meshes of another topology")
    material_slots: StringProperty(default="", description="Material slots the extension added (JSON list; Clear removes them)")
    pose_file: StringProperty(name="Pose File", subtype="FILE_PATH", default="",
                              description="SMPL-style pose sequence (.npz with poses, trans, mocap_framerate)")


classes = (CAPE_BoneMapItem, CAPE_ZValue, CAPE_ObjectSettings)


def register_pointers():
    bpy.types.Object.cape = PointerProperty(type=CAPE_ObjectSettings)


def unregister_pointers():
    del bpy.types.Object.cape
