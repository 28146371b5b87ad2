"""The Blender layer, registered here: the settings, preferences, operators and panels of ``ui/``
and the live preview's handlers of ``preview/``.

Its four subpackages, in order: ``io`` (Blender data in and out), ``preview``, ``bake``, ``ui``;
each imports only itself and those before it (tests/test_layout.py)."""
import bpy

from .io import report, state
from .preview import handlers
from .ui import operators, panels, prefs, props

_CLASSES = props.classes + prefs.classes + operators.classes + panels.classes


def register():
    report.attach_console(bpy.app.background)
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    props.register_pointers()
    handlers.register()
    state.resize_cache()


def unregister():
    handlers.unregister()
    state.frame_cache().clear()
    props.unregister_pointers()
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
    report.detach_console()
