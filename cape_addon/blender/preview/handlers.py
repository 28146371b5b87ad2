"""The persistent handlers: the live preview's frame change; forgetting cached dressers when
another file is loaded (their object pointers would be stale); and saving files that play
their bake without the extension (the live preview key is stored muted, see
:func:`preview.store_for_save`); and, at exit, releasing the onnxruntime sessions in order."""
import atexit
import gc

import bpy

from ..io import dresser, shapekeys, state
from . import ahead, preview


@bpy.app.handlers.persistent
def cape_frame_change_post(scn, depsgraph=None):
    preview.frame_changed(scn, depsgraph)


@bpy.app.handlers.persistent
def cape_load_post(*_args):
    ahead.stop()  # the frames queued belong to the objects of the file before
    dresser.forget_dressers()
    for obj in bpy.data.objects:
        if obj.type == "MESH":
            shapekeys.adopt_unmarked(obj)  # a file dressed before the keys were marked
    preview.restore_after_save(bpy.data.objects)  # a live preview stored muted shows again


@bpy.app.handlers.persistent
def cape_save_pre(*_args):
    _SAVING[:] = preview.store_for_save(bpy.data.objects)


@bpy.app.handlers.persistent
def cape_save_post(*_args):
    preview.restore_after_save([o for o in bpy.data.objects if o.as_pointer() in _SAVING])
    _SAVING.clear()


def release_at_exit():
    """At interpreter exit, while Python and onnxruntime are whole: the worker finishes its batch
    and goes, then every cached Dresser and Bundle, and with them their onnxruntime sessions, is
    released. (Left to the teardown of Python's modules, a session could be destroyed after
    onnxruntime's environment, and the process crash on its way out: once in a CI run, a
    scenario that had printed all its checks exited with SIGSEGV.) Registered after ``bpy``'s own
    exit function, it runs before it."""
    ahead.stop(wait=True)
    dresser.forget_dressers()
    state.forget_bundles()
    gc.collect()


_SAVING: list[int] = []
_HANDLERS = ((bpy.app.handlers.frame_change_post, cape_frame_change_post), (bpy.app.handlers.load_post, cape_load_post),
             (bpy.app.handlers.save_pre, cape_save_pre), (bpy.app.handlers.save_post, cape_save_post))


def register():
    for lst, fn in _HANDLERS:
        if fn not in lst:
            lst.append(fn)
    atexit.unregister(release_at_exit)
    atexit.register(release_at_exit)
    # enabled while a file is open (not at start-up, where Blender restricts bpy.data and
    # load_post follows): that file gets what opening it would have done
    if isinstance(bpy.data, bpy.types.BlendData):
        cape_load_post()


def unregister():
    for lst, fn in _HANDLERS:
        for h in list(lst):
            if getattr(h, "__name__", "") == fn.__name__:
                lst.remove(h)
    atexit.unregister(release_at_exit)
    ahead.stop()  # the worker thread goes with the extension
    dresser.forget_dressers()
