"""Add-on preferences: the model bundle, onnxruntime threads and the frame cache's size."""
import bpy

from ..io import state


def _changed(self, context):
    state.forget_bundles()


class CAPE_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = state.PACKAGE

    bundle_dir: bpy.props.StringProperty(
        name="Model Bundle", subtype="DIR_PATH", default="", update=_changed,
        description="Folder of a CAPE model bundle (bundle.json, decoder.onnx, ...). Empty: the bundle shipped with the extension",
    )
    threads: bpy.props.IntProperty(
        name="Decoder Threads", default=0, min=0, max=256,
        description="onnxruntime threads for decoding (0: one per core)",
    )

    cache_mb: bpy.props.IntProperty(
        name="Frame Cache (MB)", default=state.DEFAULT_CACHE_MB, min=0, max=65536, update=lambda self, ctx: state.resize_cache(),
        description="Memory for decoded frames of the live preview: a frame played or scrubbed to again is only "
                    "written, not decoded (the least recently used frames go first; 0 turns the cache off)",
    )

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "bundle_dir")
        col.label(text=f"In use: {state.bundle_dir_for(None)}", icon="INFO")
        col.prop(self, "threads")
        col.prop(self, "cache_mb")
        c = state.frame_cache()
        col.label(text=f"Cached: {len(c)} frames, {c.nbytes / 2**20:.0f} MB", icon="INFO")


classes = (CAPE_AddonPreferences,)
