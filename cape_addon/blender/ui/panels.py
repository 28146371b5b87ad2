"""The N-panel (3D viewport sidebar, tab "CAPE"). Layout only."""
import bpy

from ..io import dresser, report, scene, state


class _Base:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CAPE"


#: characters per line of a wrapped label (the sidebar at its default width)
WRAP = 44


def _wrapped(layout, text: str, icon: str = "NONE") -> None:
    """``text`` as labels of at most :data:`WRAP` characters (a label does not wrap itself), the
    first with ``icon``, the others indented to match."""
    import textwrap

    for i, line in enumerate(textwrap.wrap(text, WRAP) or [""]):
        layout.label(text=line, icon=icon if i == 0 else ("BLANK1" if icon != "NONE" else "NONE"))


def _target(context):
    obj = context.object
    return obj if obj is not None and obj.type == "MESH" else None


class _Sub(_Base):
    """A sub-panel of the main one, shown for a mesh object."""

    bl_parent_id = "CAPE_PT_main"

    @classmethod
    def poll(cls, context):
        return _target(context) is not None


class CAPE_PT_main(_Base, bpy.types.Panel):
    bl_label = "CAPE Clothing"

    def draw(self, context):
        layout = self.layout
        layout.operator("cape.add_body", icon="OUTLINER_OB_ARMATURE")
        obj = _target(context)
        box = layout.box()
        if obj is None:
            box.label(text="Select a rigged body mesh", icon="INFO")
            return
        box.label(text=f"Mesh: {obj.name}", icon="MESH_DATA")
        try:
            arm = scene.armature_of(obj)
            box.label(text=f"Armature: {arm.name}", icon="ARMATURE_DATA")
        except report.USER_ERRORS as exc:
            box.label(text=str(exc), icon="ERROR")
        if obj.cape.status:
            box.label(text=obj.cape.status, icon="ERROR")


class CAPE_PT_model(_Sub, bpy.types.Panel):
    bl_label = "Model"

    def draw(self, context):
        obj = _target(context)
        col = self.layout.column()
        try:
            b = state.bundle_for(obj)
            col.label(text=f"Bundle: {b.name}", icon="FILE_3D")
            col.label(text=f"{b.vertex_count} vertices, z {b.latent_size}, {len(b.outfits)} outfits")
            if not b.trained:
                col.label(text="Untrained placeholder network", icon="ERROR")
            if b.motion is not None:
                col.label(text=f"Motion input: the last {b.motion.window_s:g} s (Dynamics)", icon="ANIM")
            _wrapped(col.column(align=True), f"Licence: {b.licence}", icon="UNLOCKED" if b.redistributable else "LOCKED")
            if not b.redistributable:
                col.label(text="Not redistributable: do not share it", icon="ERROR")
            from ..io import fitting

            if not fitting.same_topology(obj, b):
                fit = fitting.stored_fit(obj, b)
                row = col.row()
                if fit is None:
                    row.label(text="Other topology than the bundle's body", icon="INFO")
                else:
                    i = fit.info
                    row.label(text=f"Fitted: {i['vertices'] - i['invalid']}/{i['vertices']} vertices dressed", icon="CHECKMARK")
                    from ...core.fit import residual_line

                    _wrapped(col.column(align=True), residual_line(i), icon="MOD_SHRINKWRAP")
                    bare = [f"{r} {v['bare']}" for r, v in i.get("regions", {}).items() if v["bare"]]
                    if bare:  # the garment regions with vertices left bare (the fit's report)
                        _wrapped(col.column(align=True), "Bare: " + ", ".join(bare), icon="INFO")
                col.operator("cape.fit", icon="MOD_SHRINKWRAP", text="Fit to Mesh" if fit is None else "Refit to Mesh")
        except report.USER_ERRORS as exc:
            col.label(text=str(exc), icon="ERROR")
        col.prop(obj.cape, "bundle_path")


class CAPE_PT_bone_map(_Base, bpy.types.Panel):
    bl_label = "Bone Map"
    bl_parent_id = "CAPE_PT_model"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        obj = _target(context)
        layout = self.layout
        row = layout.row(align=True)
        row.operator("cape.detect_bones", icon="BONE_DATA")
        row.operator("cape.import_pose", icon="ARMATURE_DATA", text="Import Pose File")
        try:
            arm = scene.armature_of(obj)
        except report.USER_ERRORS:
            arm = None
        col = layout.column(align=True)
        for it in obj.cape.bone_map:
            row = col.row(align=True)
            row.label(text=it.joint)
            if arm is not None:
                row.prop_search(it, "bone", arm.data, "bones", text="")
            else:
                row.prop(it, "bone", text="")


def _has_motion(obj) -> bool:
    """Whether the object's bundle has a motion input (the Dynamics setting applies)."""
    try:
        return state.bundle_for(obj, networks=False).motion is not None
    except Exception:  # noqa: BLE001 - a broken bundle is reported by the Model panel
        return False


class CAPE_PT_clothing(_Sub, bpy.types.Panel):
    bl_label = "Clothing"

    def draw(self, context):
        s = _target(context).cape
        col = self.layout.column()
        col.prop(s, "outfit")
        row = col.row(align=True)
        row.prop(s, "seed")
        row.operator("cape.resample", text="", icon="FILE_REFRESH")
        col.prop(s, "strength", slider=True)
        if _has_motion(_target(context)):
            col.prop(s, "dynamics", slider=True)
            if s.live and s.motion_status and s.dynamics > 0:
                _wrapped(col.column(align=True), f"Preview at Dynamics 0: {s.motion_status} (the bake sets each frame)",
                         icon="INFO")
        col.prop(s, "keep_outside")
        row = col.row(align=True)
        row.operator("cape.dress", icon="MOD_CLOTH")
        row.prop(s, "live", toggle=True, icon="PLAY")


class CAPE_PT_advanced(_Base, bpy.types.Panel):
    bl_label = "Advanced"
    bl_parent_id = "CAPE_PT_clothing"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = _target(context).cape
        col = self.layout.column(align=True)
        if not s.z:
            col.label(text="z is drawn from the seed when you dress")
        for i, it in enumerate(s.z):
            col.prop(it, "value", text=f"z[{i}]")


class CAPE_PT_bake(_Sub, bpy.types.Panel):
    bl_label = "Bake"

    def draw(self, context):
        obj = _target(context)
        s = obj.cape
        col = self.layout.column()
        row = col.row(align=True)
        row.prop(s, "bake_start")
        row.prop(s, "bake_end")
        col.operator("cape.bake", icon="RENDER_ANIMATION")
        if s.baked:
            col.label(text=f"Baked frames {s.baked_start}–{s.baked_end}", icon="CHECKMARK")
            try:
                if dresser.settings_signature(obj, state.bundle_for(obj, networks=False)) != s.baked_settings:
                    col.label(text="Settings changed since the bake: re-bake", icon="ERROR")
            except report.USER_ERRORS:
                pass
        col.separator()
        col.prop(s, "alembic_path")
        col.operator("cape.export_alembic", icon="EXPORT")
        col.prop(s, "usd_path")
        col.operator("cape.export_usd", icon="EXPORT")


class CAPE_PT_encode(_Sub, bpy.types.Panel):
    bl_label = "Encode"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        col = self.layout.column()
        col.prop(_target(context).cape, "encode_source")
        col.operator("cape.encode", icon="IMPORT")


class CAPE_PT_clear(_Sub, bpy.types.Panel):
    bl_label = "Clear"
    bl_options = {"HIDE_HEADER"}

    def draw(self, context):
        self.layout.operator("cape.clear", icon="TRASH")


classes = (CAPE_PT_main, CAPE_PT_model, CAPE_PT_bone_map, CAPE_PT_clothing, CAPE_PT_advanced, CAPE_PT_bake,
           CAPE_PT_encode, CAPE_PT_clear)
