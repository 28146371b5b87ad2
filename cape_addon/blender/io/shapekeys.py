"""The last stage of the data path: the extension's shape keys (the live preview's
``CAPE_preview``, one ``CAPE_bake_<frame>`` per baked frame keyed on at its frame), written as
one buffer each, marked as the extension's own so that a user's key of the same name is never
overwritten or deleted, and removed with their F-curves."""
from __future__ import annotations

import functools

import numpy as np

from ...core.dressing import DressError
from . import compat
from .scene import key_coords, listed

PREVIEW_KEY = "CAPE_preview"
BAKE_PREFIX = "CAPE_bake_"
BASIS_NAME = "Basis"


def ensure_basis(obj, settings):
    """Give the mesh a Basis shape key if it has none (remembered, so Clear removes it)."""
    if obj.data.shape_keys is None or len(obj.data.shape_keys.key_blocks) == 0:
        obj.shape_key_add(name=BASIS_NAME, from_mix=False)
        settings.created_basis = True
    return obj.data.shape_keys.reference_key


#: ID property on the mesh's shape-key datablock: name → signature of every key the extension
#: made (:func:`owns`). Shape keys themselves hold no custom properties, and a name alone is not
#: a mark: a user's own key may be called CAPE_preview.
OWNED = "cape_owned"
_SAMPLES = 8  # vertices whose coordinates sign a key


@functools.lru_cache(maxsize=64)
def _rows(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, _SAMPLES).astype(np.int64))


def _signature(co: np.ndarray) -> str:
    import hashlib

    return hashlib.blake2b(np.ascontiguousarray(co, np.float32).tobytes(), digest_size=8).hexdigest()


def _key_signature(kb) -> str:
    data = kb.data
    return _signature(np.array([data[int(i)].co for i in _rows(len(data))], np.float32))


def owns(obj, name: str) -> bool:
    """Whether the shape key ``name`` of ``obj`` is one the extension made: recorded in the
    mesh's :data:`OWNED` mark, and its coordinates still those it wrote (a key the user removed
    and re-created under that name, or painted over, is the user's)."""
    keys = obj.data.shape_keys
    if keys is None:
        return False
    kb = keys.key_blocks.get(name)
    rec = keys.get(OWNED)
    return kb is not None and rec is not None and rec.get(name) == _key_signature(kb)


def _mark(keys, name: str, co: np.ndarray) -> None:
    rec = keys.get(OWNED)
    if rec is None:
        keys[OWNED] = {}
        rec = keys[OWNED]
    co = co.reshape(-1, 3)
    rec[name] = _signature(co[_rows(len(co))])


def check_names_free(obj, names) -> None:
    """Raise DressError where a shape key the extension would write under one of ``names`` is
    there already and is not its own: never overwritten, never deleted."""
    keys = obj.data.shape_keys
    if keys is None:
        return
    taken = [n for n in names if n in keys.key_blocks and not owns(obj, n)]
    if taken:
        raise DressError(f"{obj.name} has its own shape key{'s' if len(taken) > 1 else ''} named "
                         f"{listed([repr(t) for t in taken])}, a name the extension uses: rename "
                         f"{'them' if len(taken) > 1 else 'it'} first (CAPE never changes a key it did not make)")


def adopt_unmarked(obj) -> None:
    """A file dressed before keys were marked (no :data:`OWNED` record): the keys named like the
    extension's on an object whose settings say it was dressed or baked become its own, once."""
    keys = obj.data.shape_keys if obj.type == "MESH" else None
    if keys is None or OWNED in keys or not (obj.cape.baked or obj.cape.live):
        return
    for kb in keys.key_blocks:
        if kb.name.startswith(BAKE_PREFIX) or kb.name == PREVIEW_KEY:
            _mark(keys, kb.name, key_coords(kb))


def write_key(obj, name: str, coords: np.ndarray, value: float = 1.0):
    """Create or overwrite the extension's shape key ``name`` with absolute coordinates (V, 3);
    DressError where a key of that name is not the extension's (:func:`check_names_free`)."""
    check_names_free(obj, [name])
    keys = obj.data.shape_keys
    kb = keys.key_blocks.get(name)
    if kb is None:
        kb = obj.shape_key_add(name=name, from_mix=False)
        kb.relative_key = keys.reference_key
    co = np.ascontiguousarray(coords, dtype=np.float32).reshape(-1, 3)
    compat.key_points(kb).foreach_set("co", co.ravel())
    _mark(keys, name, co)
    kb.value = value
    obj.data.update()
    return kb


def our_keys(obj, include_preview: bool = True) -> list[str]:
    """The names of the shape keys the extension made on ``obj`` (:func:`owns`): its bake keys,
    and with ``include_preview`` the live preview key."""
    keys = obj.data.shape_keys
    if keys is None or OWNED not in keys:
        return []
    return [kb.name for kb in keys.key_blocks
            if (kb.name.startswith(BAKE_PREFIX) or (include_preview and kb.name == PREVIEW_KEY)) and owns(obj, kb.name)]


def _fcurve_key_name(fc) -> str | None:
    p = fc.data_path
    if p.startswith('key_blocks["') and p.endswith('"].value'):
        return p[len('key_blocks["'):-len('"].value')]
    return None


def remove_keys(obj, settings, names: list[str]) -> None:
    """Remove shape keys and their F-curves; then the Basis and action if the extension made
    them and nothing else uses them."""
    import bpy

    keys = obj.data.shape_keys
    if keys is None:
        return
    names = set(names)
    fcurves, action, _ = compat.key_fcurves(keys)
    if fcurves is not None:
        for fc in [fc for fc in fcurves if _fcurve_key_name(fc) in names]:
            fcurves.remove(fc)
    rec = keys.get(OWNED)
    for name in names:
        kb = keys.key_blocks.get(name)
        if kb is not None:
            obj.shape_key_remove(kb)
        if rec is not None and name in rec:
            del rec[name]
    if settings.created_action:
        act = bpy.data.actions.get(settings.created_action)
        if act is not None and compat.action_is_empty(act):
            if keys.animation_data is not None and keys.animation_data.action == act:
                keys.animation_data.action = None
            bpy.data.actions.remove(act)
            settings.created_action = ""
        elif act is None:
            settings.created_action = ""
    if keys.animation_data is not None and keys.animation_data.action is None and not keys.animation_data.drivers:
        keys.animation_data_clear()
    if settings.created_basis and len(keys.key_blocks) == 1:
        obj.shape_key_remove(keys.key_blocks[0])
        settings.created_basis = False
    obj.data.update()


def key_per_frame(obj, settings, frames: list[int], coords: np.ndarray) -> None:
    """One shape key per frame, keyed (constant interpolation) so that exactly one is at 1 on
    each frame of the range and all are at 0 outside it."""
    import bpy

    keys = obj.data.shape_keys
    names = [f"{BAKE_PREFIX}{f}" for f in frames]
    check_names_free(obj, names)
    for name, co in zip(names, coords):
        kb = obj.shape_key_add(name=name, from_mix=False)
        kb.relative_key = keys.reference_key
        co = np.ascontiguousarray(co, dtype=np.float32).reshape(-1, 3)
        compat.key_points(kb).foreach_set("co", co.ravel())
        _mark(keys, name, co)
        kb.value = 0.0
    fcurves, action, created = compat.key_fcurves(keys, create=True)
    if created:
        settings.created_action = action.name
    constant = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["CONSTANT"].value
    for name, f in zip(names, frames):
        fc = fcurves.new(data_path=f'key_blocks["{name}"].value')
        pts = np.array([(f - 1, 0.0), (f, 1.0), (f + 1, 0.0)], np.float32)
        fc.keyframe_points.add(len(pts))
        fc.keyframe_points.foreach_set("co", pts.ravel())
        fc.keyframe_points.foreach_set("interpolation", [constant] * len(pts))
        fc.update()
    obj.data.update()
