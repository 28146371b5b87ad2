"""The Bake operator's interactive path, driven through its own invoke() and modal() with fake
events (headless Blender runs no window loop): timer steps bake to the end with progress; Esc
cancels and leaves the object exactly as it was."""
import types

import bpy

import _bl

_bl.enable()
ops = _bl.addon("blender.ui.operators")
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(30)
_bl.activate(obj)
before = _bl.snapshot(obj)


class WM:
    def __init__(self):
        self.progress = []
        self.handlers = []

    def progress_begin(self, a, b):
        self.progress.append(("begin", a, b))

    def progress_update(self, v):
        self.progress.append(v)

    def progress_end(self):
        self.progress.append("end")

    def event_timer_add(self, dt, window=None):
        return "timer"

    def event_timer_remove(self, t):
        self.progress.append("timer removed")

    def modal_handler_add(self, op):
        self.handlers.append(op)


def operator(**props):
    """An instance-like stand-in with the operator class's own methods bound to it."""
    op = types.SimpleNamespace(**{"frame_start": ops.UNSET, "frame_end": ops.UNSET, "_job": None, "_timer": None,
                                  "reports": [], **props})
    for name in ("invoke", "modal", "_start", "_range", "_end", "_finished"):
        setattr(op, name, getattr(ops.CAPE_OT_bake, name).__get__(op))
    op.report = lambda level, text: op.reports.append((set(level), text))
    return op


def context(wm):
    return types.SimpleNamespace(window_manager=wm, window=None, area=None, object=obj, scene=bpy.context.scene,
                                 mode="OBJECT", view_layer=bpy.context.view_layer)


TIMER, ESC, MOUSE = (types.SimpleNamespace(type=t) for t in ("TIMER", "ESC", "MOUSEMOVE"))

# cancel after a step: nothing changed
wm = WM()
op = operator(frame_start=1, frame_end=30)
ctx = context(wm)
assert op.invoke(ctx, MOUSE) == {"RUNNING_MODAL"} and wm.handlers == [op]
assert op.modal(ctx, TIMER) == {"RUNNING_MODAL"}
assert op.modal(ctx, MOUSE) == {"PASS_THROUGH"}
assert op.modal(ctx, ESC) == {"CANCELLED"}
assert "timer removed" in wm.progress and wm.progress[-1] == "end"
assert op.reports[-1] == ({"WARNING"}, "Bake cancelled: nothing was changed")
_bl.assert_same(before, _bl.snapshot(obj), "Esc mid-bake")

# run to the end on timer events: keys for every frame, progress reported
wm = WM()
op = operator(frame_start=1, frame_end=30)
ctx = context(wm)
assert op.invoke(ctx, MOUSE) == {"RUNNING_MODAL"}
for _ in range(10000):
    r = op.modal(ctx, TIMER)
    if r != {"RUNNING_MODAL"}:
        break
assert r == {"FINISHED"}, r
values = [v for v in wm.progress if isinstance(v, int)]
assert values == sorted(values) and values[-1] >= 95, values
names = [k.name for k in obj.data.shape_keys.key_blocks]
assert names == ["Basis"] + [f"CAPE_bake_{f}" for f in range(1, 31)], names
assert op.reports[-1][0] == {"INFO"} and op.reports[-1][1].startswith("Baked frames 1–30")

# settings changed while it runs (the panel stays live) do not mix into the bake: every frame is
# baked with the settings it started with, and the panel then says they changed since
dresser = _bl.addon("blender.io.dresser")
state = _bl.addon("blender.io.state")
ref = {f: _bl.offsets(obj, f"CAPE_bake_{f}") for f in range(1, 31)}
wm = WM()
op = operator(frame_start=1, frame_end=30)
ctx = context(wm)
assert op.invoke(ctx, MOUSE) == {"RUNNING_MODAL"}
assert op._job.phase == "pose" and op._job.i == 0  # started, nothing posed or decoded yet (no timing involved)
z0 = obj.cape.z[0].value
obj.cape.strength, obj.cape.z[0].value = 0.3, z0 + 1.5
for _ in range(10000):
    r = op.modal(ctx, TIMER)
    if r != {"RUNNING_MODAL"}:
        break
assert r == {"FINISHED"}, r
worst = max(float(abs(_bl.offsets(obj, f"CAPE_bake_{f}") - ref[f]).max()) for f in range(1, 31))
assert worst < 1e-6, f"the settings changed mid-bake went into it: {worst} m"
bundle = state.bundle_for(obj, networks=False)
assert dresser.settings_signature(obj, bundle) != obj.cape.baked_settings  # "Settings changed since the bake"
obj.cape.strength, obj.cape.z[0].value = 1.0, z0
assert dresser.settings_signature(obj, bundle) == obj.cape.baked_settings
obj.cape.keep_outside = not obj.cape.keep_outside
assert dresser.settings_signature(obj, bundle) != obj.cape.baked_settings
obj.cape.keep_outside = not obj.cape.keep_outside
print("MODAL BAKE OK")
