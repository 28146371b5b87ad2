"""Add-on preferences: the model bundle and onnxruntime threads."""
import bpy

from . import state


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

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "bundle_dir")
        col.label(text=f"In use: {state.bundle_dir_for(None)}", icon="INFO")
        col.prop(self, "threads")


classes = (CAPE_AddonPreferences,)
