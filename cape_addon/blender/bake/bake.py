"""Baking a frame range to one shape key per frame (in steps, for a modal operator); its files:
:mod:`.export`."""
from __future__ import annotations

import time

import bpy
import numpy as np

from ...core.dressing import frame_range
from ..io import scene, shapekeys
from ..io.dresser import (_BAKING, decode_frames, decode_settings, make_dresser, motion_for, set_live, set_z,
                          settings_signature, wants_motion)
from ..preview import ahead


class BakeJob:
    """Bake a frame range to one shape key per frame, in steps (so a modal operator can show
    progress and cancel). Nothing is written before the last step; :meth:`cancel` (or any error)
    leaves the object and the current frame exactly as they were.

    Phases: ``pose`` (frame by frame: set the frame, read the mapped bones), ``decode``
    (batched), ``write`` (shape keys and keyframes, at once). ``timings`` holds seconds per phase
    (``keep_outside``, the posed-frame Keep Outside done during ``decode``, counted apart).

    A bundle with a motion input (at Dynamics above 0) also needs each frame's past window: read
    from the armature's action as the live preview reads it (so a bake equals the preview),
    or, where the action is not the pose (constraints, drivers, NLA), by setting the frames of
    the first frame's window too in the ``pose`` phase (:attr:`motion_source` says which).
    """

    def __init__(self, context, obj, start: int, end: int):
        self.scene = context.scene
        self.obj = obj
        self.frames = frame_range(start, end)
        shapekeys.check_names_free(obj, [f"{shapekeys.BAKE_PREFIX}{f}" for f in self.frames])
        self.dresser, self.arm = make_dresser(obj)
        # the settings as the bake starts (checked now, not after posing every frame): what the
        # panel shows while it runs does not mix into it
        self.settings = decode_settings(obj, self.dresser.bundle)
        self.signature = settings_signature(obj, self.dresser.bundle)
        ahead.drop()  # the bake has the cores now
        self.names = self.dresser.pose_bones
        self.frame0 = (self.scene.frame_current, self.scene.frame_subframe)
        self.pre: list[int] = []  # frames before the range posed for the window (not baked)
        self.motion_source = "none"
        if wants_motion(obj, self.dresser):
            from ..io.poses import scene_fps, why_not_from_action, window_frames

            if why_not_from_action(self.arm) is None:
                self.motion_source = "action"
            else:
                self.motion_source = "frames"
                back = window_frames(self.dresser.motion, scene_fps(self.scene), self.frames[0])[:-1]
                self.pre = [int(f) for f in back]
        self.pose_frames = self.pre + self.frames
        self.motion = None
        self.posed = np.empty((len(self.pose_frames), len(self.names), 4, 4))
        self.coords = None
        self.i = 0
        self.phase = "pose"
        self.timings = {"pose": 0.0, "decode": 0.0, "keep_outside": 0.0, "write": 0.0}
        self.done = False
        self._released = False
        _BAKING.add(self)

    @property
    def progress(self) -> float:
        n = len(self.frames)
        if self.phase == "pose":
            return 0.45 * self.i / len(self.pose_frames)
        if self.phase == "decode":
            return 0.45 + 0.5 * self.i / n
        return 0.95 if not self.done else 1.0

    def _release(self):
        if not self._released:
            self._released = True
            _BAKING.discard(self)
            self.scene.frame_set(self.frame0[0], subframe=self.frame0[1])

    def step(self, budget_s: float = 0.1) -> bool:
        """Work for about ``budget_s`` seconds; returns True when the bake is complete."""
        t0 = time.perf_counter()
        try:
            if self.phase == "pose":
                while self.i < len(self.pose_frames):  # at least one frame per step
                    self.scene.frame_set(self.pose_frames[self.i])
                    dg = bpy.context.evaluated_depsgraph_get()
                    self.posed[self.i] = scene.posed_bones(self.arm.evaluated_get(dg), self.names)
                    self.i += 1
                    if time.perf_counter() - t0 >= budget_s:
                        break
                if self.i == len(self.pose_frames):
                    self.motion = self._motion()
                    self.posed = self.posed[len(self.pre):]
                self.timings["pose"] += time.perf_counter() - t0
                if self.i == len(self.pose_frames):
                    self.phase, self.i = "decode", 0
                    self.coords = np.empty((len(self.frames), len(self.dresser.rest_vertices), 3), np.float32)
            elif self.phase == "decode":
                B = self.dresser.decoder.max_batch
                k0 = self.dresser.timings["keep_outside"]
                while self.i < len(self.frames):  # at least one batch per step
                    e = min(len(self.frames), self.i + B)
                    m = None if self.motion is None else self.motion[self.i:e]
                    self.coords[self.i:e] = decode_frames(self.obj, self.dresser, self.posed[self.i:e], motion=m,
                                                            settings=self.settings)
                    self.i = e
                    if time.perf_counter() - t0 >= budget_s:
                        break
                k = self.dresser.timings["keep_outside"] - k0  # posed-frame Keep Outside, apart
                self.timings["keep_outside"] += k
                self.timings["decode"] += time.perf_counter() - t0 - k
                if self.i == len(self.frames):
                    self.phase = "write"
            elif self.phase == "write":
                self._release()
                self._write()
                self.timings["write"] += time.perf_counter() - t0
                self.done = True
        except BaseException:
            self._release()
            raise
        return self.done

    def _motion(self):
        """The frames' motion input, once every frame is posed (None: Dynamics 0 or pose-only)."""
        if self.motion_source == "action":
            return motion_for(self.obj, self.dresser, self.arm, self.frames, wanted=True)[0]
        if self.motion_source == "frames":
            from ..io.poses import scene_fps

            n = len(self.pre)
            return self.dresser.motion_input(self.posed, scene_fps(self.scene), np.arange(n, len(self.pose_frames)))
        return None

    def _write(self):
        obj, s = self.obj, self.obj.cape
        # replace the previous bake and the preview; then the new keys
        set_live(obj, False)
        shapekeys.remove_keys(obj, s, shapekeys.our_keys(obj))
        shapekeys.ensure_basis(obj, s)
        shapekeys.key_per_frame(obj, s, self.frames, self.coords)
        s.baked, s.baked_start, s.baked_end = True, self.frames[0], self.frames[-1]
        s.baked_settings = self.signature
        if len(s.z) != self.dresser.bundle.latent_size:
            set_z(obj, self.settings["z"])

    def cancel(self):
        self._release()

    def run(self, report=None) -> dict:
        """Run to completion (scripts, background mode); ``report(fraction, phase)`` per step."""
        while not self.step(0.5):
            if report is not None:
                report(self.progress, self.phase)
        if report is not None:
            report(1.0, "done")
        return self.timings


def bake(context, obj, start: int, end: int, report=None) -> dict:
    return BakeJob(context, obj, start, end).run(report)
