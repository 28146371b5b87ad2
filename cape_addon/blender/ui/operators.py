"""Operators: each polls, gathers settings, calls one function of the layer (:mod:`.preview`, :mod:`.bake`,
:mod:`.fitting`, :mod:`.encode`, ...), and reports."""
from __future__ import annotations

import random

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

from ...core.bonemap import auto_bone_map, required_joints
from ...core.dressing import DressError, check_bone_map
from ..bake import bake, export
from ..io import body, dresser, encode, report, scene, shapekeys, state
from ..preview import preview

log = report.logger("operators")


#: "not given" for integer operator properties (frames may be negative, so -1 will not do)
UNSET = -(2**31)


def _mesh(context):
    obj = context.object
    return obj if obj is not None and obj.type == "MESH" else None


def _report_error(op, exc) -> set:
    """One error report: the message of a user error, or, for anything else (a bug), a line
    naming the report file that holds its traceback (:mod:`.report`)."""
    if isinstance(exc, report.USER_ERRORS):
        op.report({"ERROR"}, str(exc))
    else:
        op.report({"ERROR"}, report.internal_error(exc, type(op).bl_idname))
    return {"CANCELLED"}


class _Runs:
    """Mixin: ``execute`` calls ``run(context)``, which returns the report (a string, or
    (level, text), or None), and turns the add-on's user errors into one error report; the
    operators themselves only gather settings, call the core and say what happened. The
    operator's ``bl_idname`` comes from its class name (``CAPE_OT_fit`` is ``cape.fit``, the
    name Blender gives that class anyway); ``bl_options`` default to register and undo."""

    bl_options = {"REGISTER", "UNDO"}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        prefix, sep, name = cls.__name__.partition("_OT_")
        if sep and name:
            cls.bl_idname = f"{prefix.lower()}.{name}"

    def execute(self, context):
        try:
            said = self.run(context, *self._targets(context))
        except Exception as exc:  # noqa: BLE001 (user errors say why; anything else is reported as a bug)
            return _report_error(self, exc)
        if said:
            level, text = ("INFO", said) if isinstance(said, str) else said
            self.report({level}, text)
        return {"FINISHED"}

    def _targets(self, context) -> tuple:
        return ()


class _OnMesh(_Runs):
    """Mixin: available for the active mesh object, in Object Mode unless ``any_mode``;
    ``run(context, obj)`` gets that object."""

    any_mode = False
    edits_mesh = True  # changes the mesh data (shape keys, fit, materials): refused on a shared mesh

    @classmethod
    def poll(cls, context):
        return _mesh(context) is not None and (cls.any_mode or context.mode == "OBJECT")

    def _targets(self, context) -> tuple:
        obj = _mesh(context)
        if self.edits_mesh:
            scene.check_own_mesh(obj)
        return (obj,)


class CAPE_OT_add_body(_Runs, bpy.types.Operator):
    """Add the model bundle's body: a T-pose armature and the skinned mesh, ready to pose"""
    bl_label = "Add Body"

    bundle_path: StringProperty(name="Bundle", default="", subtype="DIR_PATH",
                                description="Bundle whose body to add (default: the preferences' bundle)")

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"

    def run(self, context):
        path, where = (bpy.path.abspath(self.bundle_path), "given") if self.bundle_path else state.bundle_source(None)
        bundle = state.get_bundle(path, networks=False, where=where)
        obj, arm = body.add_body(context, bundle)
        if self.bundle_path:
            obj.cape.bundle_path = path
        return f"Added {obj.name} rigged to {arm.name} ({bundle.name})"


class CAPE_OT_detect_bones(_OnMesh, bpy.types.Operator):
    """Fill the bone map from the armature's bone names (SMPL-style names)"""
    bl_label = "Detect Bones"
    any_mode = True
    edits_mesh = False  # the bone map is the object's setting

    def run(self, context, obj):
        missing = dresser.detect_bone_map(obj, overwrite=True)
        if missing:
            return "WARNING", f"No bone found for {', '.join(missing)}: pick them in the bone map"
        return "All joints mapped"


class CAPE_OT_dress(_OnMesh, bpy.types.Operator):
    """Dress the mesh: a preview shape key for the current pose, updated live on frame changes"""
    bl_label = "Dress"

    fit: BoolProperty(name="Fit First", default=False,
                      description="If the mesh has another topology than the bundle's body and no fit yet, fit it first")

    def invoke(self, context, event):
        from ..io import fitting

        obj = _mesh(context)
        try:
            bundle = state.bundle_for(obj)
            needs_fit = fitting.needs_fit(obj, bundle)
        except report.USER_ERRORS as exc:
            return _report_error(self, exc)
        if needs_fit:  # offer the fit
            self.fit = True
            return context.window_manager.invoke_confirm(
                self, event, title="Fit the bundle's body to this mesh?",
                message=f"{obj.name} has another topology than the bundle's body; CAPE fits its body to it once "
                        "(stored on the mesh), then dresses through that correspondence.", confirm_text="Fit and Dress")
        return self.execute(context)

    def run(self, context, obj):
        d = preview.dress(obj, allow_fit=self.fit)
        note = "" if d.bundle.trained else " (placeholder bundle: untrained network)"
        if d.fit is not None:
            note += f"; through the fit ({d.fit.info['invalid']} of {d.fit.info['vertices']} vertices left bare)"
        return f"Dressed {obj.name} with {d.bundle.name}{note}"


class CAPE_OT_fit(_OnMesh, bpy.types.Operator):
    """Fit the bundle's body to this mesh (another topology) in its rest pose, once; dressing then goes through it"""
    bl_label = "Fit to Mesh"

    def run(self, context, obj):
        from ..io import fitting

        bundle = state.bundle_for(obj)
        if fitting.same_topology(obj, bundle):
            raise DressError(f"{obj.name} already has the bundle body's topology: no fit needed")
        arm = scene.armature_of(obj)
        mapping, detected = dresser.resolve_bone_map(obj, arm, required_joints(bundle.condition_joints))
        check_bone_map(mapping, {b.name for b in arm.data.bones}, bundle.condition_joints)
        fit = fitting.fit_mesh(obj, bundle, mapping)
        if detected:
            dresser.set_bone_map(obj.cape, mapping, required_joints(bundle.condition_joints))
        preview.refresh_preview(obj)
        i = fit.info
        return (f"Fitted {obj.name}: {i['vertices'] - i['invalid']} of {i['vertices']} vertices dressed; "
                f"{i['invalid']} left bare ({i['no_clothing_region']} hands/head/feet, {i['too_far']} too far, "
                f"{i['normals_disagree']} normals disagree)")


class CAPE_OT_import_pose(_Runs, bpy.types.Operator):
    """Key an SMPL-style pose sequence (.npz: poses, trans, mocap_framerate, as AMASS stores them) on the armature"""
    bl_label = "Import Pose File"

    filepath: StringProperty(subtype="FILE_PATH", default="")
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    frame_start: IntProperty(name="Start Frame", default=UNSET, description="First frame (default: the scene's start)")
    translation: BoolProperty(name="Translation", default=True, description="Key the root translation (relative to the first frame)")
    scene_range: BoolProperty(name="Set Frame Range", default=False,
                              description="Set the scene's frame range to the keyed motion (as Blender's BVH importer can)")

    @classmethod
    def poll(cls, context):
        obj = context.object
        return obj is not None and obj.type in ("ARMATURE", "MESH") and context.mode in ("OBJECT", "POSE")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context):
        from ...core.body import SMPL_JOINT_NAMES
        from ...core.posefile import read_pose_file, resample
        from ..io import animate

        obj = context.object
        arm = obj if obj.type == "ARMATURE" else scene.armature_of(obj)
        seq = read_pose_file(bpy.path.abspath(self.filepath))
        scn = context.scene
        fps = scn.render.fps / (scn.render.fps_base or 1.0)
        seq = resample(seq, fps)
        # every SMPL joint the rig has (more than the conditioning ones: the whole body moves)
        mapping = auto_bone_map([b.name for b in arm.data.bones], list(SMPL_JOINT_NAMES))
        if obj.type == "MESH":
            mapping.update(dresser.resolve_bone_map(obj, arm, list(SMPL_JOINT_NAMES))[0])
        missing = [j for j in ("Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Shoulder", "R_Shoulder") if j not in mapping]
        if missing:
            raise DressError(f"{arm.name}: no bones found for {', '.join(missing)} (SMPL, SMPL-X or MakeHuman names)")
        bundle = state.bundle_for(obj if obj.type == "MESH" else None, networks=False)
        start = self.frame_start if self.frame_start != UNSET else context.scene.frame_start
        last = animate.apply_motion(arm, bundle, seq.poses, seq.trans if self.translation else None, mapping,
                                    frame_start=start, relative_translation=True)
        ranged = ""
        if self.scene_range and (scn.frame_start, scn.frame_end) != (start, last):
            ranged = f"; the scene's frame range {scn.frame_start}–{scn.frame_end} is now {start}–{last}"
            scn.frame_start, scn.frame_end = start, last
        return (f"Keyed {len(seq.poses)} frames ({start}–{last}) on {arm.name} from {self.filepath} "
                f"({len(mapping)} SMPL joints mapped, resampled to {fps:g} fps){ranged}")


class CAPE_OT_resample(_OnMesh, bpy.types.Operator):
    """New style: pick a new seed and draw z ~ N(0, I) from it"""
    bl_label = "Resample"
    any_mode = True

    seed: IntProperty(name="Seed", default=-1, min=-1, description="Seed to use (-1: a new random one)")

    def run(self, context, obj):
        state.bundle_for(obj, networks=False)  # a broken bundle: its message, and the seed stays
        seed = self.seed if self.seed >= 0 else random.SystemRandom().randrange(0, 2**31 - 1)
        obj.cape.seed = seed  # its update draws z and refreshes the preview once
        return ("WARNING", obj.cape.status) if obj.cape.status else None


class CAPE_OT_bake(_OnMesh, bpy.types.Operator):
    """Bake the frame range to one shape key per frame (Esc cancels and changes nothing)"""
    bl_label = "Bake"

    frame_start: IntProperty(name="Start", default=UNSET)
    frame_end: IntProperty(name="End", default=UNSET)

    _job = None
    _timer = None

    def _range(self, obj):
        s = obj.cape
        a = self.frame_start if self.frame_start != UNSET else s.bake_start
        b = self.frame_end if self.frame_end != UNSET else s.bake_end
        return a, b

    def _start(self, context, obj):
        self._job = bake.BakeJob(context, obj, *self._range(obj))

    def run(self, context, obj):
        self._start(context, obj)
        job = self._job
        wm = context.window_manager
        wm.progress_begin(0, 100)
        last = [-1]

        def report(frac, phase):
            wm.progress_update(int(frac * 100))
            pct = int(frac * 100) // 10 * 10
            if bpy.app.background and pct != last[0]:
                last[0] = pct
                log.info("bake %s: %3d%% (%s)", job.obj.name, pct, phase)
        try:
            job.run(report)
        finally:
            wm.progress_end()
        return self._finished()

    def _finished(self) -> str:
        j = self._job
        t = j.timings
        return (f"Baked frames {j.frames[0]}–{j.frames[-1]} of {j.obj.name} "
                f"(poses {t['pose']:.1f} s, decoding {t['decode']:.1f} s, keys {t['write']:.1f} s)")

    def invoke(self, context, event):
        try:
            self._start(context, _mesh(context))
        except Exception as exc:  # noqa: BLE001
            return _report_error(self, exc)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        if event.type == "ESC":
            self._job.cancel()
            self._end(context)
            self.report({"WARNING"}, "Bake cancelled: nothing was changed")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            done = self._job.step(0.1)
        except Exception as exc:  # noqa: BLE001 (the job has let go of everything: nothing changed)
            self._end(context)
            return _report_error(self, exc)
        wm.progress_update(int(self._job.progress * 100))
        if context.area:
            context.area.header_text_set(f"CAPE bake: {int(self._job.progress * 100)}% ({self._job.phase}), Esc to cancel")
        if done:
            self._end(context)
            self.report({"INFO"}, self._finished())
            return {"FINISHED"}
        return {"RUNNING_MODAL"}

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.area:
            context.area.header_text_set(None)


class CAPE_OT_encode(_OnMesh, bpy.types.Operator):
    """Set z and strength from a clothed mesh of the same topology in the rest pose (encoder)"""
    bl_label = "Encode"
    any_mode = True

    source: StringProperty(name="Source", default="", description="Source object name (default: the panel's choice)")

    def run(self, context, obj):
        src = bpy.data.objects.get(self.source) if self.source else obj.cape.encode_source
        z, strength = encode.encode_from(obj, src)
        preview.refresh_preview(obj)
        return f"Encoded {src.name}: strength {strength:.2f}"


class CAPE_OT_clear(_OnMesh, bpy.types.Operator):
    """Remove every shape key and keyframe the extension made; the mesh is as before dressing"""
    bl_label = "Clear"

    def run(self, context, obj):
        n = len(shapekeys.our_keys(obj))
        encode.clear(obj)
        return f"Removed {n} CAPE shape keys from {obj.name}"


class _Export(_OnMesh):
    """Mixin: export the baked object to ``filepath`` (default: the panel's ``path_setting``)
    through ``export.<exporter>``."""

    bl_options = {"REGISTER"}
    edits_mesh = False
    path_setting = exporter = ""

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="", description="Default: the panel's path")

    def run(self, context, obj):
        path = self.filepath or getattr(obj.cape, self.path_setting)
        a, b = getattr(export, self.exporter)(context, obj, path)
        return f"Wrote {export.alembic_target(path)} (frames {a}–{b})"


class CAPE_OT_export_alembic(_Export, bpy.types.Operator):
    """Export the dressed object over its baked range to Alembic (writes a file: not undoable; the previous file is replaced only when the new one is complete)"""
    bl_label = "Export Alembic"
    path_setting, exporter = "alembic_path", "export_alembic"


class CAPE_OT_export_usd(_Export, bpy.types.Operator):
    """Export the dressed object over its baked range to USD, one time sample per frame (writes a file: not undoable; the previous file is replaced only when the new one is complete)"""
    bl_label = "Export USD"
    path_setting, exporter = "usd_path", "export_usd"


classes = (CAPE_OT_add_body, CAPE_OT_detect_bones, CAPE_OT_dress, CAPE_OT_fit, CAPE_OT_import_pose, CAPE_OT_resample, CAPE_OT_bake,
           CAPE_OT_encode, CAPE_OT_clear, CAPE_OT_export_alembic, CAPE_OT_export_usd)
