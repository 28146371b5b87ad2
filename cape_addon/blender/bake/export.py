"""The bake's files: the dressed object over its baked range through Blender's Alembic and USD
exporters, written under a temporary name and renamed when complete."""
from __future__ import annotations

import os

import bpy

from ...core.atomic import replaced
from ...core.dressing import DressError
from ..preview.preview import showing_bake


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
        with replaced(path, f"{what} file") as tmp, showing_bake(obj):  # the bake, not the live preview
            write(tmp, s)
    except (OSError, RuntimeError) as exc:  # the exporter's own errors (unwritable path, ...) too
        raise DressError(f"{what} export failed: {exc}") from None
    finally:
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active
    return s.baked_start, s.baked_end
