"""A new process opens the saved .blend: the bake and the settings are intact and live."""
import json
import os
import sys

import bpy
import numpy as np

import _bl

out = sys.argv[-1]
bpy.ops.wm.open_mainfile(filepath=os.path.join(out, "workflow.blend"))
_bl.enable()
obj = bpy.data.objects["CAPE Body"]
s = obj.cape
with open(os.path.join(out, "expect.json")) as fh:
    e = json.load(fh)
assert s.seed == e["seed"] and s.outfit == e["outfit"] and abs(s.strength - e["strength"]) < 1e-7
np.testing.assert_allclose([it.value for it in s.z], e["z"], rtol=0, atol=0)
assert [[b.joint, b.bone] for b in s.bone_map] == e["bones"]
assert s.baked and (s.baked_start, s.baked_end) == (1, 24)
names = [k.name for k in obj.data.shape_keys.key_blocks]
assert names == ["Basis"] + [f"CAPE_bake_{f}" for f in range(1, 25)]
assert len(_bl.fcurves_of(obj.data.shape_keys)) == 24
scn = bpy.context.scene
scn.frame_set(7)
np.testing.assert_allclose(_bl.evaluated_world(obj), np.load(os.path.join(out, "frame7.npy")), atol=1e-6)
# the persistent handler is there after load, and live preview works
assert any(getattr(h, "__name__", "") == "cape_frame_change_post" for h in bpy.app.handlers.frame_change_post)
_bl.activate(obj)
assert bpy.ops.cape.dress() == {"FINISHED"}
scn.frame_set(8)
prev8 = _bl.offsets(obj, "CAPE_preview")
np.testing.assert_allclose(prev8, _bl.offsets(obj, "CAPE_bake_8"), atol=1e-6)
assert all(k.mute for k in obj.data.shape_keys.key_blocks if k.name.startswith("CAPE_bake_"))  # preview wins
obj.cape.live = False
assert "CAPE_preview" not in obj.data.shape_keys.key_blocks
assert not any(k.mute for k in obj.data.shape_keys.key_blocks)
print("RELOAD OK")
