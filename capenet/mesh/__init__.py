"""Mesh utilities: CoMA-style sampling hierarchy (numpy / scipy only).

Names are re-exported lazily from :mod:`capenet.mesh.hierarchy` so that
``python -m capenet.mesh.hierarchy --bench`` runs without a double import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = [
    "DECIMATION_CACHE",
    "HIERARCHY_CACHE",
    "MeshHierarchy",
    "barycentric_upsampling",
    "build_hierarchy",
    "cached_decimation",
    "cached_hierarchy",
    "decimate_qem",
    "hierarchy_cache_key",
]

if TYPE_CHECKING:  # pragma: no cover
    from .hierarchy import (MeshHierarchy, barycentric_upsampling, build_hierarchy,
                            DECIMATION_CACHE, HIERARCHY_CACHE, cached_decimation, cached_hierarchy, decimate_qem,
                            hierarchy_cache_key)


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module(".hierarchy", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
