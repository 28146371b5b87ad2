"""One error path that tells the truth: a bug inside an operator (even a bare ValueError) is not
reported as the user's fault but as an internal error naming a report file with the traceback
and the versions; a user error still gets its own message; a bug in the live preview sets the
status once instead of raising on every frame. Nothing changes in any case."""
import os
import sys

import bpy

import _bl

obj, arm = _bl.dressed_body(sys.argv[-1], 12)
preview = _bl.addon("blender.preview.preview")
scn = bpy.context.scene


def bug(*_a, **_k):
    raise ValueError("a bug's own message")


before = _bl.snapshot(obj)
real = preview.dress
preview.dress = bug
try:
    msg = _bl.expect_error(bpy.ops.cape.dress, "CAPE internal error in cape.dress (a bug, not your input): details in ")
finally:
    preview.dress = real
path = msg.split("details in ")[1].strip().splitlines()[0]
text = open(path, encoding="utf-8").read()
for want in ("Traceback", "ValueError: a bug's own message", "Blender 5.0", "onnxruntime 1.", "CAPE Clothing 0.", "numpy 1."):
    assert want in text, (want, text[:2000])
_bl.assert_same(before, _bl.snapshot(obj), "after an internal error")
# a user error keeps its own message and writes no report
n = len(os.listdir(os.path.dirname(path)))
obj.cape.bundle_path = "/nonexistent/bundle"
_bl.expect_error(bpy.ops.cape.dress, "is not a folder")
obj.cape.bundle_path = ""
assert len(os.listdir(os.path.dirname(path))) == n
# the live preview: a bug sets the status (once), the frame change goes on
real_decode = preview._decode_current
preview._decode_current = lambda *a, **k: bug()
try:
    scn.frame_set(5)
    scn.frame_set(6)
finally:
    preview._decode_current = real_decode
assert obj.cape.status.startswith("CAPE internal error in the live preview"), obj.cape.status
assert len(os.listdir(os.path.dirname(path))) == n + 1  # one report for the two frames
scn.frame_set(7)
assert obj.cape.status == "", obj.cape.status  # fixed: the next frame clears it
print("INTERNAL ERROR OK")
