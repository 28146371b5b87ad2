"""A .blend saved with Live Preview on over a bake plays the bake (phase "save" writes it with
the extension; phase "plain" opens it in a Blender without the extension; phase "ext" opens it
with the extension: the live preview is back over the bake; phase "enable_after" enables the
extension with the file already open: the same)."""
import os
import sys

import bpy
import numpy as np

phase, out = sys.argv[-2], sys.argv[-1]
path = os.path.join(out, "live.blend")


def world(obj):
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    return co.reshape(-1, 3)


if phase == "save":
    import _bl

    _bl.enable()
    _bl.clean_scene()
    scn = bpy.context.scene
    obj, arm = _bl.add_body_with_motion(12)
    _bl.activate(obj)
    obj.cape.seed = 5
    assert bpy.ops.cape.bake(frame_start=1, frame_end=12) == {"FINISHED"}
    scn.frame_set(3)
    np.save(os.path.join(out, "bake3.npy"), world(obj))
    obj.cape.seed = 9  # another style in the live preview, so it differs from the bake
    assert bpy.ops.cape.dress() == {"FINISHED"}
    scn.frame_set(9)
    kbs = obj.data.shape_keys.key_blocks
    assert obj.cape.live and not kbs["CAPE_preview"].mute and kbs["CAPE_bake_9"].mute
    bpy.ops.wm.save_as_mainfile(filepath=path)
    # the session is as before the save: the preview still wins
    assert not kbs["CAPE_preview"].mute and all(k.mute for k in kbs if k.name.startswith("CAPE_bake_"))
    print("SAVED PREVIEW OK")
elif phase == "plain":
    import addon_utils

    assert not any(m.__name__.endswith("cape_clothing") for m in addon_utils.modules(refresh=True)), "extension present"
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects["CAPE Body"]
    bpy.context.scene.frame_set(3)
    np.testing.assert_allclose(world(obj), np.load(os.path.join(out, "bake3.npy")), atol=1e-5)
    print("PLAIN PLAYS THE BAKE OK")
elif phase == "enable_after":  # the file is open when the user enables the extension
    import _bl

    bpy.ops.wm.open_mainfile(filepath=path)
    _bl.enable()
    obj = bpy.data.objects["CAPE Body"]
    kbs = obj.data.shape_keys.key_blocks
    assert obj.cape.live and not kbs["CAPE_preview"].mute and all(k.mute for k in kbs if k.name.startswith("CAPE_bake_"))
    bpy.context.scene.frame_set(4)  # and the live preview follows the frames
    assert not kbs["CAPE_preview"].mute and obj.cape.status == "", obj.cape.status
    print("ENABLED AFTER OPENING OK")
else:
    import _bl

    _bl.enable()  # as in Blender, the extension is there before the file loads
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects["CAPE Body"]
    kbs = obj.data.shape_keys.key_blocks
    assert obj.cape.live and not kbs["CAPE_preview"].mute and all(k.mute for k in kbs if k.name.startswith("CAPE_bake_"))
    print("EXT LIVE AGAIN OK")
