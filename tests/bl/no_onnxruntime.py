"""Without onnxruntime the extension still loads and adds bodies; dressing says why it cannot
and changes nothing."""
import sys

sys.modules["onnxruntime"] = None  # any `import onnxruntime` now fails, as on a broken install

import bpy  # noqa: E402

import _bl  # noqa: E402

_bl.enable()
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(6)
for op, kw in ((bpy.ops.cape.dress, {}), (bpy.ops.cape.bake, {"frame_start": 1, "frame_end": 4})):
    _bl.activate(obj)
    before = _bl.snapshot(obj)
    msg = _bl.expect_error(op, "onnxruntime is not available", **kw)
    assert "reinstall the CAPE extension" in msg
    _bl.assert_same(before, _bl.snapshot(obj), "without onnxruntime")
# live preview toggled in the panel: refused with the reason shown, nothing changed
before = _bl.snapshot(obj)
obj.cape.live = True
assert not obj.cape.live and "onnxruntime is not available" in obj.cape.status
obj.cape.status = ""
_bl.assert_same(before, _bl.snapshot(obj), "live toggle without onnxruntime")
print("NO ORT OK")
