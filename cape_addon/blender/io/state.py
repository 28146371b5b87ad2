"""Which bundle an object uses, and a cache of loaded bundles (validated once per file change)."""
from __future__ import annotations

import os

import bpy

from ...core.bundle import Bundle, BundleError, check_bundle_networks, load_bundle
from ...core.framecache import FrameCache

PACKAGE = __package__.rsplit(".", 2)[0]  # "bl_ext.<repo>.cape_clothing", or "cape_addon" from a checkout (this is <it>.blender.io)
_PKG_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_BUNDLE_NAME = "cape-anny-default"


def default_bundle_dir() -> str:
    """The bundle shipped inside the extension (or, from a source checkout, in ``models/``)."""
    for cand in (os.path.join(_PKG_DIR, "models", DEFAULT_BUNDLE_NAME),
                 os.path.join(os.path.dirname(_PKG_DIR), "models", DEFAULT_BUNDLE_NAME)):
        if os.path.isdir(cand):
            return cand
    return os.path.join(_PKG_DIR, "models", DEFAULT_BUNDLE_NAME)


def preferences():
    addon = bpy.context.preferences.addons.get(PACKAGE)
    return addon.preferences if addon else None


#: where a missing bundle folder was set, and what to do (by :func:`bundle_source`'s answer)
_WHERE = {"object": "the object's Bundle Override (CAPE ▸ Model): clear it or pick the bundle's folder",
          "preferences": "the add-on preferences' model bundle: pick the bundle's folder there",
          "default": "the extension's own bundle is missing: reinstall the extension, or set a bundle in its preferences",
          "given": "the bundle path given (the Bundle option, bake_anim.py --bundle)"}


def bundle_source(obj=None) -> tuple[str, str]:
    """(bundle folder, where it was set: "object", "preferences" or "default"): the object's own
    choice (Bundle Override), else the preferences', else the shipped default."""
    if obj is not None and getattr(obj, "cape", None) is not None and obj.cape.bundle_path:
        return os.path.normpath(bpy.path.abspath(obj.cape.bundle_path)), "object"
    prefs = preferences()
    if prefs is not None and prefs.bundle_dir:
        return os.path.normpath(bpy.path.abspath(prefs.bundle_dir)), "preferences"
    return default_bundle_dir(), "default"


def bundle_dir_for(obj=None) -> str:
    """Bundle folder: the object's own choice, else the preferences', else the shipped default."""
    return bundle_source(obj)[0]


def threads() -> int:
    prefs = preferences()
    return int(prefs.threads) if prefs is not None else 0


#: the frame cache's default size: about 3,000 frames of the default body
DEFAULT_CACHE_MB = 512
_FRAMES = FrameCache(DEFAULT_CACHE_MB * 2**20)


def frame_cache() -> FrameCache:
    """The live preview's cache of decoded frames (:mod:`cape_addon.core.framecache`), sized by
    the preferences."""
    return _FRAMES


def resize_cache() -> None:
    prefs = preferences()
    _FRAMES.resize((prefs.cache_mb if prefs is not None else DEFAULT_CACHE_MB) * 2**20)


_CACHE: dict[str, tuple[tuple, Bundle]] = {}


def _stamp(path: str) -> tuple:
    out = []
    for name in sorted(os.listdir(path)) if os.path.isdir(path) else []:
        try:
            st = os.stat(os.path.join(path, name))
            out.append((name, st.st_size, st.st_mtime_ns))
        except OSError:
            pass
    return tuple(out)


def get_bundle(path: str, networks: bool = True, where: str = "preferences") -> Bundle:
    """Load (or reuse) a validated bundle; raises BundleError / RuntimeMissing. ``where``: where
    the path was set (:func:`bundle_source`), which a missing folder's message names.

    With ``networks=False`` only the manifest and body asset are checked (enough to add the
    body, and possible without onnxruntime); the ONNX checks run on first use for decoding."""
    if not os.path.isdir(path):
        raise BundleError(f"bundle {path!r}: is not a folder (set in {_WHERE[where]})")
    stamp = _stamp(path)
    hit = _CACHE.get(path)
    if hit and hit[0] == stamp:
        bundle = hit[1]
    else:
        bundle = load_bundle(path, check_networks=False)
        _CACHE[path] = (stamp, bundle)
    if networks and not bundle.networks_checked:
        check_bundle_networks(bundle)
    return bundle


def bundle_for(obj, networks: bool = True) -> Bundle:
    path, where = bundle_source(obj)
    return get_bundle(path, networks, where)


def forget_bundles() -> None:
    _CACHE.clear()
    _FRAMES.clear()
