"""The live preview: the ``CAPE_preview`` shape key for the current pose, re-dressed on frame
changes and setting changes; its bookkeeping around saves; garments as materials per dressing."""
from __future__ import annotations

import contextlib

from ...core.dressing import Dresser
from ...core.framecache import frame_key
from ...core.runtime import sample_z
from ..io import report, shapekeys, state
from ..io.dresser import (
    _BAKING, _MUTED, action_source, cached_dresser, current_pose, decode_frames, decode_settings, make_dresser, motion_for, outfit_vector,
    set_live, set_z, z_vector,
)
from ..io.report import USER_ERRORS
from . import ahead

log = report.logger("preview")


# ------------------------------------------------------------------ preview
def has_preview(obj) -> bool:
    """Whether ``obj`` has the live preview key the extension made (:func:`.shapekeys.owns`)."""
    return shapekeys.owns(obj, shapekeys.PREVIEW_KEY)


def dress(obj, depsgraph=None, allow_fit: bool = False) -> Dresser:
    """Write the preview shape key for the current pose (creating Basis and key if needed).
    Validates first: on error nothing is changed (``allow_fit``: fit a mesh of another topology
    first if it has no fit yet)."""
    shapekeys.check_names_free(obj, [shapekeys.PREVIEW_KEY])
    d, arm = make_dresser(obj, allow_fit=allow_fit)
    coords = _decode_current(obj, d, arm, depsgraph)
    if len(obj.cape.z) != d.bundle.latent_size:
        set_z(obj, sample_z(obj.cape.seed, d.bundle.latent_size))
    shapekeys.ensure_basis(obj, obj.cape)
    shapekeys.write_key(obj, shapekeys.PREVIEW_KEY, coords)
    split_garments(obj, d)
    mute_bake(obj, True)
    obj.cape.status = ""
    set_live(obj, True)
    return d


def _decode_current(obj, dresser, arm, depsgraph=None):
    """(1, V, 3) shape-key coordinates of the current frame: its pose from the depsgraph, its
    motion window from the action (:func:`.dresser.motion_for`); where the window cannot be had,
    Dynamics 0, and ``obj.cape.motion_status`` says why. Through the frame cache; for a rig
    driven by its action, the frames ahead are decoded meanwhile (:mod:`.ahead`)."""
    import bpy

    scn = bpy.context.scene
    frame = scn.frame_current + scn.frame_subframe
    source = action_source(dresser, arm)
    motion, why = motion_for(obj, dresser, arm, [frame], source=source)
    if obj.cape.motion_status != why:
        obj.cape.motion_status = why
    cache = state.frame_cache()
    if cache.cap <= 0:
        return decode_frames(obj, dresser, current_pose(dresser, arm, depsgraph), motion=motion)
    s = obj.cape
    # everything the frame depends on: the Dresser (bundle, fit, bone map, rest shape, skin),
    # the settings, and the pose: for an action-driven rig the action (its fingerprint), the
    # frame and the scene's frame rate (the window's), else every bone read and the motion window
    from ..io.poses import scene_fps

    settings = (obj.as_pointer(), dresser.cache_token, s.outfit, z_vector(s, dresser.bundle.latent_size),
                round(s.strength, 9), s.keep_outside, round(s.dynamics, 9), round(scene_fps(scn), 9))
    src, fp = source
    if src is None:
        posed = current_pose(dresser, arm, depsgraph)
        key = frame_key(*settings, posed, motion if motion is not None else "no motion")
        coords = cache.get(key)
        if coords is None:
            coords = decode_frames(obj, dresser, posed, motion=motion)
            cache.put(key, coords)
        return coords
    prefix = frame_key(*settings, fp)
    key_of = lambda f: frame_key(prefix, float(f))  # noqa: E731
    ahead.harvest(cache)
    key = key_of(frame)
    coords = cache.get(key)
    if coords is None:
        coords = ahead.take(key)  # the worker is on it: wait
        if coords is None:
            coords = decode_frames(obj, dresser, current_pose(dresser, arm, depsgraph), motion=motion)
        cache.put(key, coords)
    if scn.frame_subframe == 0 and ahead.wanted(prefix, frame):
        last = scn.frame_end if scn.frame_end >= frame else frame + ahead.AHEAD_FRAMES
        coming = [float(f) for f in range(int(frame) + 1, int(min(frame + ahead.AHEAD_FRAMES, last)) + 1)]
        ahead.schedule(prefix, key_of, [f for f in coming if key_of(f) not in cache], frame + ahead.AHEAD_FRAMES,
                       lambda part: _ahead_inputs(obj, dresser, arm, source, part))
    return coords


def _ahead_inputs(obj, dresser, arm, source, frames: list[float]):
    """What the worker needs to decode ``frames`` (read now, on the main thread): the Dresser and
    the keyword arguments of :meth:`Dresser.coordinates` (decode_frames' own). ``source``:
    :func:`.dresser.action_source`'s (ActionPoses, fingerprint)."""
    motion, _ = motion_for(obj, dresser, arm, frames, source=source)
    kw = decode_settings(obj, dresser.bundle)
    if motion is None:
        kw["dynamics"] = 0.0
    return dresser, dict(kw, posed=source[0].at(frames), motion=motion)


def split_garments(obj, dresser) -> None:
    """Garments as materials for this dressing (:mod:`.materials`)."""
    from ..io import materials

    bundle = dresser.bundle
    top, bottom = materials.garment_split(obj, dresser, z_vector(obj.cape, bundle.latent_size), outfit_vector(obj, bundle))
    materials.apply(obj, top, bottom)


#: the status while the object is in Edit Mode (the preview follows again after it)
PAUSED_IN_EDIT = "Live preview paused in Edit Mode (it follows again in Object Mode)"


def refresh_preview(obj, depsgraph=None) -> None:
    """Re-decode the preview key if the object has one (one decode)."""
    if not has_preview(obj):
        return
    if obj.mode == "EDIT":  # leaving Edit Mode writes the edit mesh's keys back: a write now would be lost
        if obj.cape.status != PAUSED_IN_EDIT:
            obj.cape.status = PAUSED_IN_EDIT
        return
    try:
        d, arm = cached_dresser(obj)
        coords = _decode_current(obj, d, arm, depsgraph)
        shapekeys.write_key(obj, shapekeys.PREVIEW_KEY, coords)
        obj.cape.status = ""
    except Exception as exc:  # noqa: BLE001 (a frame handler must not raise: the status says why)
        said = str(exc) if isinstance(exc, USER_ERRORS) else None
        if said is None:  # a bug: one report (its traceback in a file) until the status clears
            if not obj.cape.status.startswith("CAPE internal error"):
                obj.cape.status = report.internal_error(exc, "the live preview")
        elif obj.cape.status != said:
            obj.cape.status = said
            log.warning("%s: %s", obj.name, said)


def mute_bake(obj, mute: bool) -> None:
    """Mute (or unmute) the extension's bake keys; a user's key is never touched."""
    for name in shapekeys.our_keys(obj, include_preview=False):
        obj.data.shape_keys.key_blocks[name].mute = mute


def _baked(obj) -> bool:
    return bool(shapekeys.our_keys(obj, include_preview=False))


def store_for_save(objects) -> list[int]:
    """Before a save: where a live preview hides a bake, store the preview muted and the bake
    unmuted, so the file plays its bake in a Blender without the extension (a render farm, a
    colleague); :func:`restore_after_save` undoes it after the save and on load. Returns the
    pointers of the objects changed."""
    out = []
    for obj in objects:
        if obj.type == "MESH" and has_preview(obj) and _baked(obj):
            obj.data.shape_keys.key_blocks[shapekeys.PREVIEW_KEY].mute = True
            mute_bake(obj, False)
            out.append(obj.as_pointer())
    return out


def restore_after_save(objects) -> None:
    """The live preview shows again over the bake (after a save, or a load of such a file)."""
    for obj in objects:
        if obj.type == "MESH" and has_preview(obj) and obj.cape.live:
            obj.data.shape_keys.key_blocks[shapekeys.PREVIEW_KEY].mute = False
            mute_bake(obj, True)


#: pointers of the objects whose bake an export is writing (:func:`showing_bake`)
_SHOWING_BAKE: set[int] = set()


@contextlib.contextmanager
def showing_bake(obj):
    """Meanwhile ``obj`` plays its bake, not its live preview: the preview key muted and not
    re-dressed on frame changes, the bake keys unmuted (an export writes the bake, whatever the
    panel previews); as they were afterwards."""
    changed = store_for_save([obj])
    _SHOWING_BAKE.add(obj.as_pointer())
    try:
        yield
    finally:
        _SHOWING_BAKE.discard(obj.as_pointer())
        if changed:
            restore_after_save([obj])


def remove_preview(obj) -> None:
    if has_preview(obj):
        shapekeys.remove_keys(obj, obj.cape, [shapekeys.PREVIEW_KEY])
    mute_bake(obj, False)


def on_setting_changed(obj) -> None:
    if obj.as_pointer() in _MUTED:
        return
    refresh_preview(obj)


def on_seed_changed(obj) -> None:
    try:
        latent = state.bundle_for(obj, networks=False).latent_size
    except USER_ERRORS:
        return
    set_z(obj, sample_z(obj.cape.seed, latent))
    refresh_preview(obj)


def on_live_changed(obj) -> None:
    """Live on: dress now and follow frame changes (bake keys muted meanwhile). Live off:
    remove the preview key (the bake, if any, shows again)."""
    if obj.as_pointer() in _MUTED:
        return
    if obj.cape.live:
        try:
            dress(obj)
        except USER_ERRORS as exc:
            obj.cape.status = str(exc)
            log.warning("%s: %s", obj.name, exc)
            set_live(obj, False)
    else:
        remove_preview(obj)


def frame_changed(scn, depsgraph) -> None:
    """frame_change_post: re-dress every live object of the scene for its new pose."""
    if any(not job._released for job in list(_BAKING)):
        return
    for obj in scn.objects:
        if obj.type == "MESH" and obj.cape.live and obj.as_pointer() not in _SHOWING_BAKE and has_preview(obj):
            refresh_preview(obj, depsgraph)
