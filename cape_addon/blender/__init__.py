"""The Blender layer: properties, preferences, operators, panels (``ui/``) and the live-preview
handlers (``preview/``)."""
import bpy

from .io import state
from .preview import handlers
from .ui import operators, panels, prefs, props

_CLASSES = props.classes + prefs.classes + operators.classes + panels.classes


def register():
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
