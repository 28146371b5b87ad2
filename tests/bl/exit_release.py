"""At exit, the extension releases its onnxruntime sessions itself, while Python and onnxruntime
are whole: the decode-ahead worker finishes the batch it is on, then every session of the
preview, the worker and the bundle cache is gone before Python tears its modules down (left to
that teardown, a session can outlive onnxruntime's environment and crash the process on its way
out). The check is an exit function registered before the extension's, so it runs after it."""
import atexit
import sys
import weakref

import bpy
import addon_utils  # (after bpy: it ships inside it)

import _bl

SESSIONS: list = []  # weak references only: the check must not keep a session alive itself


def check():
    alive = sum(r() is not None for r in SESSIONS)
    print(f"EXIT CHECK: {alive} of {len(SESSIONS)} sessions alive", flush=True)
    if alive == 0 and SESSIONS:
        print("RELEASED AT EXIT OK", flush=True)


atexit.register(check)
addon_utils.disable(_bl.EXT)  # (if enabled at start-up) registered below: its exit function after the check's
obj, arm = _bl.dressed_body(sys.argv[1], 60)
scn = bpy.context.scene
for f in range(1, 6):
    scn.frame_set(f)  # the preview decodes; the worker gets the frames ahead
# a jump past the frames queued: the frames after it are queued afresh (counted until the next
# frame change harvests them, however fast the worker is), the worker likely still on them
scn.frame_set(40)
ahead = _bl.addon("blender.preview.ahead")
assert ahead.pending() > 0, "nothing queued ahead: the exit would not wait for the worker"
bundle = _bl.addon("blender.io.state").bundle_for(obj)
SESSIONS += [weakref.ref(s) for s in bundle._sessions.values()]
SESSIONS += [weakref.ref(s) for d in ahead._DECODERS.values() for s in d.bundle._sessions.values()]
assert len(SESSIONS) >= 2, SESSIONS
del bundle
print("QUEUED AHEAD AT EXIT", flush=True)
