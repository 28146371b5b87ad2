"""The Dresser of a Blender mesh and the settings it is built from: bone map, style code,
outfit; a cache of the last one per object (the live preview reuses it on every frame change)."""
from __future__ import annotations

import hashlib
import itertools
import json
import weakref
from contextlib import contextmanager

import bpy
import numpy as np

from ...core.bonemap import auto_bone_map, required_joints
from ...core.dressing import Dresser, DressError, check_bone_map
from ...core.materials import BOTTOM, TOP
from ...core.runtime import outfit_one_hot, sample_z
from . import scene, state

_MUTED: set[int] = set()  # objects whose z is being rewritten (one decode per change)
#: the bakes driving frame changes now (the live handler stands aside meanwhile); weak, so a job
#: dropped without cancel() (an error in a caller, a script that gave up) cannot leave the live
#: preview suspended
_BAKING: weakref.WeakSet = weakref.WeakSet()  # of bake.BakeJob


# ------------------------------------------------------------------ settings helpers
def bone_map_dict(settings) -> dict[str, str]:
    return {it.joint: it.bone for it in settings.bone_map if it.bone}


def set_bone_map(settings, mapping: dict[str, str], joints: list[str]) -> None:
    settings.bone_map.clear()
    for j in joints:
        it = settings.bone_map.add()
        it.joint = j
        it.bone = mapping.get(j, "")


def detect_bone_map(obj, overwrite: bool = False) -> list[str]:
    """Fill the object's bone map from bone names; returns the joints left unmapped."""
    arm = scene.armature_of(obj)
    bundle = state.bundle_for(obj, networks=False)
    joints = required_joints(bundle.condition_joints)
    current = {} if overwrite else bone_map_dict(obj.cape)
    found = auto_bone_map([b.name for b in arm.data.bones], joints)
    merged = {j: current.get(j) or found.get(j, "") for j in joints}
    set_bone_map(obj.cape, merged, joints)
    return [j for j in joints if not merged[j]]


def resolve_bone_map(obj, arm, joints: list[str]) -> tuple[dict[str, str], bool]:
    """(joint → bone, detected): the object's bone map, or, where it has none yet, one detected
    from the armature's bone names for ``joints`` (not stored: the caller stores it once the
    operation succeeded). Dress, Fit and Import Pose all resolve the map here."""
    if obj.cape.bone_map:
        return bone_map_dict(obj.cape), False
    return auto_bone_map([b.name for b in arm.data.bones], joints), True


def z_vector(settings, latent_size: int) -> np.ndarray:
    """The object's style code; (latent_size,) float32 (from the seed while z is unset)."""
    if len(settings.z) != latent_size:
        return sample_z(settings.seed, latent_size)
    return np.array([it.value for it in settings.z], np.float32)


@contextmanager
def quietly(obj):
    """Change ``obj``'s settings without their updates (no decode per change; the caller
    refreshes once)."""
    _MUTED.add(obj.as_pointer())
    try:
        yield obj.cape
    finally:
        _MUTED.discard(obj.as_pointer())


def set_z(obj, values: np.ndarray) -> None:
    """Write z without one decode per component (the caller refreshes once)."""
    with quietly(obj) as s:
        while len(s.z) > len(values):
            s.z.remove(len(s.z) - 1)
        while len(s.z) < len(values):
            s.z.add()
        for it, v in zip(s.z, values):
            it.value = float(v)


def set_live(obj, value: bool) -> None:
    """Set the live flag without running its update (the caller has done the work)."""
    with quietly(obj) as s:
        s.live = value


def settings_signature(obj, bundle) -> str:
    """A short hash of every setting a bake depends on (the panel compares it with the bake's
    ``baked_settings`` to say the settings changed since)."""
    s = obj.cape
    d = {"bundle": bundle.path, "outfit": s.outfit, "z": [round(float(v), 6) for v in z_vector(s, bundle.latent_size)],
         "strength": round(s.strength, 6), "bones": sorted(bone_map_dict(s).items()), "keep_outside": bool(s.keep_outside),
         "fit": hashlib.sha1(s.fit_info.encode()).hexdigest() if s.fit_info else ""}
    if bundle.motion is not None:
        d["dynamics"] = round(s.dynamics, 6)
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ the dresser
def make_dresser(obj, allow_fit: bool = False) -> tuple[Dresser, object]:
    """Check everything needed to dress ``obj`` and build its :class:`Dresser`.

    A mesh of another topology than the bundle's body is dressed through its stored fit; with
    ``allow_fit`` a missing fit is made now (and stored). Raises a USER_ERRORS exception with
    the reason, having changed nothing. An empty bone map is detected from bone names and
    stored only once dressing is possible."""
    from . import fitting

    arm = scene.armature_of(obj)
    scene.check_own_mesh(obj)
    bundle = state.bundle_for(obj)
    joints = required_joints(bundle.condition_joints)
    mapping, detected = resolve_bone_map(obj, arm, joints)
    fit = None
    if not fitting.same_topology(obj, bundle):
        fit = fitting.stored_fit(obj, bundle)
        if fit is None:
            if not allow_fit:
                n = len(obj.data.vertices)
                if n != bundle.vertex_count:
                    what = f"{n} vertices, the bundle's body {bundle.vertex_count}"
                elif scene.triangles(obj.data) is None:
                    what = f"{n} vertices as the bundle's body but faces that are not triangles"
                else:
                    what = f"{n} vertices as the bundle's body but a different triangle list"
                raise DressError(f"{obj.name} has another topology than the bundle's body ({what}): "
                                 "fit it first (CAPE ▸ Model ▸ Fit to Mesh)")
            check_bone_map(mapping, {b.name for b in arm.data.bones}, bundle.condition_joints)
            fit = fitting.fit_mesh(obj, bundle, mapping)
    tails = {b.name: np.array(b.tail_local) for b in arm.data.bones}
    # the exact triangle list decides the topology; a fitted mesh of any polygons gives its surface
    tris = scene.surface_triangles(obj.data) if fit is not None else scene.triangles(obj.data)
    d = Dresser(bundle, scene.rest_coords(obj), tris, mapping, scene.bone_rest(arm),
                scene.arm_to_mesh(obj, arm), threads=state.threads(), fit=fit, bone_tails=tails,
                skin=scene.skin_weights(obj, arm))
    if detected:
        set_bone_map(obj.cape, mapping, joints)
    d.cache_token = next(_TOKENS)  # a new Dresser never shares cached frames with an older one
    _DRESSERS[obj.as_pointer()] = (_dresser_signature(obj, arm, bundle), d)
    return d, arm


#: object pointer → (signature, Dresser) of the last Dresser built for it (the live preview reuses
#: it on every frame change; reading the vertex-group weights alone takes tens of ms)
_DRESSERS: dict[int, tuple] = {}
_TOKENS = itertools.count(1)
GARMENT_GROUPS = (TOP, BOTTOM)


def _dresser_signature(obj, arm, bundle) -> tuple:
    """Everything a Dresser is built from, cheaply: the bundle, settings, armature rest pose,
    transforms, rest coordinates and topology sizes, vertex-group names, fit (not the weight
    values: after repainting weights, Dress again)."""
    me = obj.data
    rest = np.ascontiguousarray(scene.rest_coords(obj))
    bones = np.stack([np.array(b.matrix_local) for b in arm.data.bones]) if len(arm.data.bones) else np.zeros(0)
    mod = scene.armature_modifier(obj)
    return (id(bundle), arm.as_pointer(), me.as_pointer(), len(me.vertices), len(me.polygons), len(me.loops),
            hash(rest.tobytes()), hash(bones.tobytes()), scene.arm_to_mesh(obj, arm).tobytes(),
            tuple(b.name for b in arm.data.bones), tuple(b.use_deform for b in arm.data.bones),
            tuple(g.name for g in obj.vertex_groups if g.name not in GARMENT_GROUPS),  # not the garments' own (Dress adds them)
            tuple(sorted(bone_map_dict(obj.cape).items())), obj.cape.fit_info,
            state.threads(),
            (mod.use_vertex_groups, mod.use_bone_envelopes, mod.use_deform_preserve_volume, mod.use_multi_modifier,
             mod.vertex_group) if mod else None)


def cached_dresser(obj) -> tuple[Dresser, object]:
    """:func:`make_dresser`, reusing the last one built for ``obj`` while its signature holds."""
    arm = scene.armature_of(obj)
    scene.check_own_mesh(obj)
    bundle = state.bundle_for(obj)
    hit = _DRESSERS.get(obj.as_pointer())
    if hit is not None and hit[0] == _dresser_signature(obj, arm, bundle):
        return hit[1], arm
    return make_dresser(obj)


def forget_dressers() -> None:
    _DRESSERS.clear()
    _MOTIONS.clear()
    state.frame_cache().clear()


def outfit_vector(obj, bundle) -> np.ndarray:
    name = obj.cape.outfit
    if name not in bundle.outfits:
        raise DressError(f"outfit {name!r} is not one of the bundle's outfits {bundle.outfits}")
    return outfit_one_hot(bundle, name)


def decode_settings(obj, bundle) -> dict:
    """The object's settings a decode reads, as :meth:`Dresser.coordinates`' keyword arguments
    (``z``, ``outfit_one_hot``, ``strength``, ``keep_outside``, ``dynamics``), read now: a bake
    takes them once, so that settings changed while it runs do not mix into it."""
    s = obj.cape
    return {"z": z_vector(s, bundle.latent_size), "outfit_one_hot": outfit_vector(obj, bundle), "strength": s.strength,
            "keep_outside": s.keep_outside, "dynamics": s.dynamics}


def decode_frames(obj, dresser, posed: np.ndarray, progress=None, motion: np.ndarray | None = None,
                  settings: dict | None = None) -> np.ndarray:
    """(B, len(dresser.pose_bones), 4, 4) posed bone matrices → (B, V, 3) absolute shape-key
    coordinates. ``motion``: (B, size) the frames' motion input (:func:`motion_for`), or None
    (Dynamics 0). ``settings``: :func:`decode_settings`' (else the object's, read now)."""
    kw = dict(settings if settings is not None else decode_settings(obj, dresser.bundle))
    if motion is None:
        kw["dynamics"] = 0.0
    return dresser.coordinates(posed=posed, progress=progress, motion=motion, **kw)


def wants_motion(obj, dresser) -> bool:
    """Whether decoding ``obj`` needs the motion window: the bundle has a motion input and the
    object's Dynamics is above 0 (at 0 the output is the pose-only model's, window or not)."""
    return dresser.motion is not None and obj.cape.dynamics > 0


def action_source(dresser, arm):
    """(:class:`.poses.ActionPoses` of the Dresser's bones, its fingerprint), or (None, why) where
    the armature's pose is not its action (constraints, drivers, NLA)."""
    from .poses import ActionPoses

    src = ActionPoses(arm, dresser.pose_bones)
    if src.reason is not None:
        return None, src.reason
    return src, src.fingerprint()


def motion_for(obj, dresser, arm, frames, source=None, wanted: bool | None = None) -> tuple[np.ndarray | None, str]:
    """The motion input (len(frames), size) of the given (increasing) frames, from the
    armature's action (:class:`.poses.ActionPoses`, no frame change), and "" ; or (None, why)
    where the window cannot be read that way (constraints, drivers, NLA), or (None, "") where
    no window is wanted (``wanted``, else :func:`wants_motion` now). ``source``:
    :func:`action_source`'s result, where the caller has it."""
    from .poses import scene_fps

    if not (wants_motion(obj, dresser) if wanted is None else wanted):
        return None, ""
    src, fp = source if source is not None else action_source(dresser, arm)
    if src is None:
        return None, f"the armature has {fp}"
    fps = scene_fps(bpy.context.scene)
    frames = np.asarray(frames, np.float64)
    memo = (fp, dresser.cache_token, fps, frames.tobytes())
    hit = _MOTIONS.get(memo)
    if hit is not None:  # the same action, Dresser and frames: the same window (the live preview replaying)
        return hit, ""
    back = dresser.motion.frames_back(fps)
    seq = np.arange(frames[0] - back, frames[-1] + 0.5)  # contiguous frames at the scene's rate
    idx = np.rint(frames - seq[0]).astype(np.int64)
    if not np.allclose(seq[idx], frames):
        raise ValueError("motion_for: frames must be whole frames apart")
    motion = dresser.motion_input(src.at(seq), fps, idx)
    if len(_MOTIONS) >= MOTION_MEMO:
        _MOTIONS.pop(next(iter(_MOTIONS)))
    _MOTIONS[memo] = motion
    return motion, ""


#: motion inputs already computed, by (action fingerprint, Dresser, fps, frames); at most this many
MOTION_MEMO = 4096
_MOTIONS: dict = {}


def current_pose(dresser, arm, depsgraph=None) -> np.ndarray:
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    return scene.posed_bones(arm.evaluated_get(dg), dresser.pose_bones)[None]
