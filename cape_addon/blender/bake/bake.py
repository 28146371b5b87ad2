"""Baking a frame range to one shape key per frame (in steps, for a modal operator), and the
Alembic export of the bake."""
from __future__ import annotations

import os
import time

import bpy
import numpy as np

from ...core.atomic import replaced
from ...core.dressing import DressError, frame_range
from ..io import scene, shapekeys
from ..io.dresser import (_BAKING, decode_frames, make_dresser, motion_for, outfit_vector, set_live, set_z,
                          settings_signature, wants_motion, z_vector)
from ..preview import ahead



# ------------------------------------------------------------------ bake
class BakeJob:
    """Bake a frame range to one shape key per frame, in steps (so a modal operator can show
    progress and cancel). Nothing is written before the last step; :meth:`cancel` (or any error)
    leaves the object and the current frame exactly as they were.

    Phases: ``pose`` (frame by frame: set the frame, read the mapped bones), ``decode``
    (batched), ``write`` (shape keys and keyframes, at once). ``timings`` holds seconds per phase
    (``keep_outside``, the posed-frame Keep Outside done during ``decode``, counted apart).

    A bundle with a motion input (at Dynamics above 0) also needs each frame's past window: read
    from the armature's action as the live preview reads it (so a bake equals the preview),
    or, where the action is not the pose (constraints, drivers, NLA), by setting the frames of
    the first frame's window too in the ``pose`` phase (:attr:`motion_source` says which).
    """

    def __init__(self, context, obj, start: int, end: int):
        self.scene = context.scene
        self.obj = obj
        self.frames = frame_range(start, end)
        shapekeys.check_names_free(obj, [f"{shapekeys.BAKE_PREFIX}{f}" for f in self.frames])
        self.dresser, self.arm = make_dresser(obj)
        outfit_vector(obj, self.dresser.bundle)  # fail now, not after posing every frame
        ahead.drop()  # the bake has the cores now
        self.names = self.dresser.pose_bones
        self.frame0 = (self.scene.frame_current, self.scene.frame_subframe)
        self.pre: list[int] = []  # frames before the range posed for the window (not baked)
        self.motion_source = "none"
        if wants_motion(obj, self.dresser):
            from ..io.poses import scene_fps, why_not_from_action, window_frames

            if why_not_from_action(self.arm) is None:
                self.motion_source = "action"
            else:
                self.motion_source = "frames"
                back = window_frames(self.dresser.motion, scene_fps(self.scene), self.frames[0])[:-1]
                self.pre = [int(f) for f in back]
        self.pose_frames = self.pre + self.frames
        self.motion = None
        self.posed = np.empty((len(self.pose_frames), len(self.names), 4, 4))
        self.coords = None
        self.i = 0
        self.phase = "pose"
        self.timings = {"pose": 0.0, "decode": 0.0, "keep_outside": 0.0, "write": 0.0}
        self.done = False
        self._released = False
        _BAKING.add(self)

    @property
    def progress(self) -> float:
        n = len(self.frames)
        if self.phase == "pose":
            return 0.45 * self.i / len(self.pose_frames)
        if self.phase == "decode":
            return 0.45 + 0.5 * self.i / n
        return 0.95 if not self.done else 1.0

    def _release(self):
        if not self._released:
            self._released = True
            _BAKING.discard(self)
            self.scene.frame_set(self.frame0[0], subframe=self.frame0[1])

    def step(self, budget_s: float = 0.1) -> bool:
        """Work for about ``budget_s`` seconds; returns True when the bake is complete."""
        t0 = time.perf_counter()
        try:
            if self.phase == "pose":
                while self.i < len(self.pose_frames):  # at least one frame per step
                    self.scene.frame_set(self.pose_frames[self.i])
                    dg = bpy.context.evaluated_depsgraph_get()
                    self.posed[self.i] = scene.posed_bones(self.arm.evaluated_get(dg), self.names)
                    self.i += 1
                    if time.perf_counter() - t0 >= budget_s:
                        break
                if self.i == len(self.pose_frames):
                    self.motion = self._motion()
                    self.posed = self.posed[len(self.pre):]
                self.timings["pose"] += time.perf_counter() - t0
                if self.i == len(self.pose_frames):
                    self.phase, self.i = "decode", 0
                    self.coords = np.empty((len(self.frames), len(self.dresser.rest_vertices), 3), np.float32)
            elif self.phase == "decode":
                B = self.dresser.decoder.max_batch
                k0 = self.dresser.timings["keep_outside"]
                while self.i < len(self.frames):  # at least one batch per step
                    e = min(len(self.frames), self.i + B)
                    m = None if self.motion is None else self.motion[self.i:e]
                    self.coords[self.i:e] = decode_frames(self.obj, self.dresser, self.posed[self.i:e], motion=m)
                    self.i = e
                    if time.perf_counter() - t0 >= budget_s:
                        break
                k = self.dresser.timings["keep_outside"] - k0  # posed-frame Keep Outside, apart
                self.timings["keep_outside"] += k
                self.timings["decode"] += time.perf_counter() - t0 - k
                if self.i == len(self.frames):
                    self.phase = "write"
            elif self.phase == "write":
                self._release()
                self._write()
                self.timings["write"] += time.perf_counter() - t0
                self.done = True
        except BaseException:
            self._release()
            raise
        return self.done

    def _motion(self):
        """The frames' motion input, once every frame is posed (None: Dynamics 0 or pose-only)."""
        if self.motion_source == "action":
            return motion_for(self.obj, self.dresser, self.arm, self.frames)[0]
        if self.motion_source == "frames":
            from ..io.poses import scene_fps

            n = len(self.pre)
            return self.dresser.motion_input(self.posed, scene_fps(self.scene), np.arange(n, len(self.pose_frames)))
        return None

    def _write(self):
        obj, s = self.obj, self.obj.cape
        # replace the previous bake and the preview; then the new keys
        set_live(obj, False)
        shapekeys.remove_keys(obj, s, shapekeys.our_keys(obj))
        shapekeys.ensure_basis(obj, s)
        shapekeys.key_per_frame(obj, s, self.frames, self.coords)
        s.baked, s.baked_start, s.baked_end = True, self.frames[0], self.frames[-1]
        s.baked_settings = settings_signature(obj, self.dresser.bundle)
        if len(s.z) != self.dresser.bundle.latent_size:
            set_z(obj, z_vector(s, self.dresser.bundle.latent_size))

    def cancel(self):
        self._release()

    def run(self, report=None) -> dict:
        """Run to completion (scripts, background mode); ``report(fraction, phase)`` per step."""
        while not self.step(0.5):
            if report is not None:
                report(self.progress, self.phase)
        if report is not None:
            report(1.0, "done")
        return self.timings


def bake(context, obj, start: int, end: int, report=None) -> dict:
    return BakeJob(context, obj, start, end).run(report)


# ------------------------------------------------------------------ alembic
def alembic_target(filepath: str) -> str:
    """The absolute file an output path (Alembic, USD) means: relative to the .blend (``//``), or, in a file
    never saved, to the user's home folder (not the process's current folder)."""
    if filepath.startswith("//") and not bpy.data.filepath:
        return os.path.join(os.path.expanduser("~"), filepath[2:])
    return os.path.abspath(bpy.path.abspath(filepath))


#: characters Blender's Alembic exporter cannot have in the .blend's path: it writes that path
#: into the archive's description, a token map separated by ``;`` and ``=``, and aborts the
#: whole process on them (Alembic::Util::Exception, "contains separator characters")
ALEMBIC_UNSAFE = frozenset(";=")


def export_alembic(context, obj, filepath: str) -> tuple[int, int]:
    """Write the dressed object over its baked range to an Alembic file. From a .blend whose
    path holds ``;`` or ``=`` (:data:`ALEMBIC_UNSAFE`), the export runs in a child Blender on a
    copy of the file saved under a safe name (:func:`_export_in_child`), never in this process."""
    def write(tmp, s):
        kw = dict(filepath=tmp, start=s.baked_start, end=s.baked_end, selected=True, flatten=False, uvs=True,
                  normals=True, face_sets=True, apply_subdiv=False, export_hair=False, export_particles=False,
                  as_background_job=False, evaluation_mode="RENDER")
        if ALEMBIC_UNSAFE & set(bpy.data.filepath):
            _export_in_child(obj, "alembic_export", kw)
        else:
            bpy.ops.wm.alembic_export(**kw)
    return _export_baked(context, obj, filepath, "Alembic", write)


_CHILD_EXPORT = """
import json, sys
import bpy
a = json.loads(sys.argv[-1])
bpy.ops.wm.open_mainfile(filepath=a["blend"], load_ui=False, use_scripts=a["scripts"])
for o in bpy.context.view_layer.objects:
    o.select_set(o.name == a["object"])
bpy.context.view_layer.objects.active = bpy.data.objects[a["object"]]
sys.exit(0 if getattr(bpy.ops.wm, a["op"])(**a["kwargs"]) == {"FINISHED"} else 3)
"""


def _export_in_child(obj, op: str, kwargs: dict) -> None:
    """Run ``bpy.ops.wm.<op>(**kwargs)`` with ``obj`` alone selected in another Blender process
    (this one's binary, or this Python in module mode), on a copy of the open file saved to a
    temporary folder: what this process holds, unsaved changes included, without changing the
    user's file, its path or its unsaved state. Raises RuntimeError with the child's last lines
    when it fails."""
    import json
    import shutil
    import subprocess
    import sys
    import tempfile

    folder = tempfile.mkdtemp(prefix="cape-export-")
    try:
        copy = os.path.join(folder, "scene.blend")
        if ALEMBIC_UNSAFE & set(copy):
            raise RuntimeError(f"the temporary folder {folder} has ';' or '=' in its path too: set TMPDIR to another folder")
        bpy.ops.wm.save_as_mainfile(filepath=copy, copy=True, compress=False, relative_remap=False)
        arg = json.dumps({"blend": copy, "object": obj.name, "op": op, "kwargs": kwargs,
                          "scripts": bool(bpy.context.preferences.filepaths.use_scripts_auto_execute)})
        binary = bpy.app.binary_path
        if binary and not os.path.basename(binary).lower().startswith("python"):
            cmd = [binary, "-b", "--factory-startup", "--python-expr", _CHILD_EXPORT, "--", arg]
        else:  # Blender as a Python module (bpy from PyPI)
            cmd = [sys.executable, "-c", _CHILD_EXPORT, arg]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0 or not os.path.isfile(kwargs["filepath"]):
            tail = " | ".join((run.stdout + run.stderr).strip().splitlines()[-3:])
            raise RuntimeError(f"the export in a separate Blender (the .blend's path has ';' or '=') failed: {tail}")
    finally:
        shutil.rmtree(folder, ignore_errors=True)


#: the file names a USD export may have (the exporter picks the format by it)
USD_EXTENSIONS = (".usd", ".usdc", ".usda")


def export_usd(context, obj, filepath: str) -> tuple[int, int]:
    """Write the dressed object over its baked range to a USD file (.usd/.usdc/.usda): the
    evaluated mesh's points as one time sample per frame at the scene's frame rate, Z up, metres;
    its materials (the garments' CAPE_top / CAPE_bottom after Materials) as face subsets."""
    if os.path.splitext(filepath)[1].lower() not in USD_EXTENSIONS:
        raise DressError(f"the USD file {filepath!r} must end in {', '.join(USD_EXTENSIONS)}")

    def write(tmp, s):
        scn = context.scene
        was = scn.frame_start, scn.frame_end
        scn.frame_start, scn.frame_end = s.baked_start, s.baked_end  # the exporter writes the scene's range
        try:
            bpy.ops.wm.usd_export(filepath=tmp, selected_objects_only=True, export_animation=True, export_armatures=False,
                                  export_shapekeys=False, export_materials=True, export_uvmaps=True, export_normals=True,
                                  evaluation_mode="RENDER", generate_preview_surface=True, export_textures_mode="KEEP")
        finally:
            scn.frame_start, scn.frame_end = was
    return _export_baked(context, obj, filepath, "USD", write)


def _export_baked(context, obj, filepath: str, what: str, write) -> tuple[int, int]:
    """The dressed object alone, over its baked range, through one of Blender's exporters
    (``write(temporary path, settings)``), written under a temporary name and renamed when
    complete: a failed or killed export leaves the previous file as it was (and no partial file
    under the real name). The selection and active object are restored."""
    s = obj.cape
    if not s.baked:
        raise DressError(f"{obj.name} has no bake: bake a frame range first")
    if not filepath:
        raise DressError(f"choose a{'n' if what[0] in 'AEIOU' else ''} {what} file path")
    path = alembic_target(filepath)
    if os.path.isdir(path):
        raise DressError(f"the {what} path {path} is a folder: give a file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise DressError(f"the {what} file's folder {folder} does not exist")
    view_layer = context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    try:
        for o in selected:
            o.select_set(False)
        obj.select_set(True)
        view_layer.objects.active = obj
        with replaced(path, f"{what} file") as tmp:
            write(tmp, s)
    except (OSError, RuntimeError) as exc:  # the exporter's own errors (unwritable path, ...) too
        raise DressError(f"{what} export failed: {exc}") from None
    finally:
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active
    return s.baked_start, s.baked_end
