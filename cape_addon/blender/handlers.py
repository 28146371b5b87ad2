"""The persistent handlers: the live preview's frame change, and forgetting cached dressers when
another file is loaded (their object pointers would be stale)."""
import bpy

from . import dress


@bpy.app.handlers.persistent
def cape_frame_change_post(scn, depsgraph=None):
    dress.frame_changed(scn, depsgraph)


@bpy.app.handlers.persistent
def cape_load_post(*_args):
    dress.forget_dressers()


_HANDLERS = ((bpy.app.handlers.frame_change_post, cape_frame_change_post), (bpy.app.handlers.load_post, cape_load_post))


def register():
    for lst, fn in _HANDLERS:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in _HANDLERS:
        for h in list(lst):
            if getattr(h, "__name__", "") == fn.__name__:
                lst.remove(h)
    dress.forget_dressers()
