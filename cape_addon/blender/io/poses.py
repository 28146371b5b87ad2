"""Poses of frames other than the current one, without ``frame_set``: the motion window of a
frame (and, later, frames decoded ahead of the playhead).

For an armature driven by its action alone (mocap, pose files, keyframed animation), a bone's
pose at any frame follows from the action's F-curves: each bone's local transform
(location, rotation, scale) is the F-curves' value at that frame, and Blender's own
``Bone.convert_local_to_pose`` composes it with the parent's pose, honouring the bone's
inherit options. That is what :class:`ActionPoses` does.

Where something besides the action moves the bones (bone constraints, drivers, NLA strips or
an action blended with less than full influence) the F-curves are not the pose: then
:attr:`ActionPoses.reason` says why, and the caller falls back (the live preview to Dynamics 0,
saying so in the panel; the bake to setting the window's frames one by one).
"""
from __future__ import annotations

import numpy as np
from mathutils import Euler, Matrix, Quaternion, Vector

from . import compat

#: F-curve channels of a pose bone's local transform, by data path suffix: (attribute, size)
CHANNELS = {"location": 3, "rotation_quaternion": 4, "rotation_euler": 3, "rotation_axis_angle": 4, "scale": 3}


def _chain(arm, names: list[str]) -> list[str]:
    """The named bones and all their ancestors, parents before children."""
    need: set[str] = set()
    for n in names:
        b = arm.pose.bones[n]
        while b is not None and b.name not in need:
            need.add(b.name)
            b = b.parent
    return [pb.name for pb in arm.pose.bones if pb.name in need]  # pose.bones lists parents first


def why_not_from_action(arm) -> str | None:
    """Why the armature's pose at other frames cannot be read from its action's F-curves, or
    None where it can (also for an armature without animation: its pose is then the same on
    every frame)."""
    if arm.data.pose_position != "POSE":
        return "its rest position shown (Pose Position: Rest Position)"
    adt = arm.animation_data
    for pb in arm.pose.bones:
        for c in pb.constraints:
            if c.enabled and c.influence > 0:
                return f"bone constraints ({pb.name}: {c.type.replace('_', ' ').title()})"
    if adt is None:
        return None
    if any(d.data_path.startswith("pose.bones[") for d in adt.drivers):
        return "drivers on its bones"
    if adt.use_tweak_mode:
        return "an NLA strip in tweak mode"
    if any(not t.mute and len(t.strips) for t in adt.nla_tracks):
        return "NLA tracks"
    if adt.action is not None and (adt.action_influence < 1.0 or adt.action_blend_type != "REPLACE"):
        return "its action is blended (influence or blending mode)"
    return None


class ActionPoses:
    """Armature-space pose matrices of bones at any frames, from the armature's action.

    Args:
        arm: the armature object.
        names: the bones wanted (their ancestors are evaluated too).
    Attributes:
        reason: why the F-curves are not the pose (:func:`why_not_from_action`), or None.
    """

    def __init__(self, arm, names: list[str]):
        self.arm, self.names = arm, list(names)
        self.reason = why_not_from_action(arm)
        self.chain = _chain(arm, self.names)
        fcurves, _, _ = compat.key_fcurves(arm, id_type="OBJECT")
        self.curves: dict[tuple[str, str], list] = {}
        for name in self.chain:
            for attr, n in CHANNELS.items():
                path = f'pose.bones["{name}"].{attr}'
                found = [fcurves.find(path, index=i) if fcurves is not None else None for i in range(n)]
                self.curves[name, attr] = [fc if fc is not None and not fc.mute else None for fc in found]

    def fingerprint(self) -> bytes:
        """A digest of everything :meth:`at` reads: each evaluated bone's rotation mode, inherit
        options and current channel values (for channels without an F-curve), and each of its
        F-curves' keys (points, handles, interpolation), extrapolation and modifiers. Equal
        fingerprints give equal poses at every frame (so poses computed once can be reused)."""
        import hashlib

        h = hashlib.blake2b(digest_size=20)
        parts: list = [self.reason]  # the scalars, hashed once at the end; the key arrays as they come
        bones = self.arm.pose.bones
        for name in self.chain:
            pb = bones[name]
            b = pb.bone
            parts += [name, pb.rotation_mode, b.use_inherit_rotation, b.inherit_scale, b.use_local_location,
                      b.use_connect]
            for attr in CHANNELS:
                current = getattr(pb, attr)
                for i, fc in enumerate(self.curves[name, attr]):
                    if fc is None:  # the channel's own value is the pose (an animated one is the frame's)
                        parts.append(float(current[i]))
                        continue
                    kp = fc.keyframe_points
                    n = len(kp)
                    buf = np.empty(6 * n, np.float32)
                    kp.foreach_get("co", buf[:2 * n])
                    kp.foreach_get("handle_left", buf[2 * n:4 * n])
                    kp.foreach_get("handle_right", buf[4 * n:])
                    kinds = np.empty(2 * n, np.int32)
                    kp.foreach_get("interpolation", kinds[:n])
                    kp.foreach_get("easing", kinds[n:])
                    h.update(buf.tobytes())
                    h.update(kinds.tobytes())
                    parts += [n, fc.extrapolation]
                    for m in fc.modifiers:
                        parts.append(tuple((p.identifier, getattr(m, p.identifier)) for p in m.bl_rna.properties
                                           if p.type in ("FLOAT", "INT", "BOOLEAN", "ENUM") and not getattr(p, "is_array", False)))
        h.update(repr(parts).encode())
        return h.digest()

    def _value(self, pb, attr: str, frame: float):
        current = getattr(pb, attr)
        return [fc.evaluate(frame) if fc is not None else current[i] for i, fc in enumerate(self.curves[pb.name, attr])]

    def _basis(self, pb, frame: float) -> Matrix:
        loc = Vector(self._value(pb, "location", frame))
        scale = Vector(self._value(pb, "scale", frame))
        mode = pb.rotation_mode
        if mode == "QUATERNION":
            rot = Quaternion(self._value(pb, "rotation_quaternion", frame)).normalized().to_matrix()
        elif mode == "AXIS_ANGLE":
            a = self._value(pb, "rotation_axis_angle", frame)
            rot = Quaternion(Vector(a[1:]), a[0]).to_matrix() if Vector(a[1:]).length > 0 else Matrix.Identity(3)
        else:
            rot = Euler(self._value(pb, "rotation_euler", frame), mode).to_matrix()
        return Matrix.LocRotScale(loc, rot, scale)

    def at(self, frames) -> np.ndarray:
        """(len(frames), len(names), 4, 4) float64 armature-space pose matrices (what
        ``pose_bone.matrix`` holds once Blender has evaluated that frame)."""
        bones = self.arm.pose.bones
        out = np.empty((len(frames), len(self.names), 4, 4))
        for i, f in enumerate(frames):
            pose: dict[str, Matrix] = {}
            for name in self.chain:
                pb = bones[name]
                b = pb.bone
                basis = self._basis(pb, float(f))
                if pb.parent is None:
                    pose[name] = b.convert_local_to_pose(basis, b.matrix_local)
                else:
                    p = pb.parent
                    pose[name] = b.convert_local_to_pose(basis, b.matrix_local, parent_matrix=pose[p.name],
                                                         parent_matrix_local=p.bone.matrix_local)
            out[i] = [np.array(pose[n]) for n in self.names]
        return out


def scene_fps(scn) -> float:
    """The scene's frame rate, frames per second."""
    return scn.render.fps / scn.render.fps_base


def window_frames(spec, fps: float, frame: float) -> list[float]:
    """The frames of ``frame``'s motion window, oldest first, ending at ``frame``."""
    back = spec.frames_back(fps)
    return [frame - k for k in range(back, -1, -1)]
