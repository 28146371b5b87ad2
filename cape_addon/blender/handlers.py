"""The persistent frame-change handler of the live preview."""
import bpy

from . import dress


@bpy.app.handlers.persistent
def cape_frame_change_post(scn, depsgraph=None):
    dress.frame_changed(scn, depsgraph)


def register():
    if cape_frame_change_post not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(cape_frame_change_post)


def unregister():
    for h in list(bpy.app.handlers.frame_change_post):
        if getattr(h, "__name__", "") == "cape_frame_change_post":
            bpy.app.handlers.frame_change_post.remove(h)
