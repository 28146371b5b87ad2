"""What goes into ``body.npz`` and beside it: the rest vertices, the triangle list, the clothing vertices.

Vertices: the mean minimal body of the converted subjects (raw default), SMPL's ``v_template``
(``template="smpl"``, the packed default) or a mesh/array file the user gives; faces: the user's
``faces`` file (``.obj``/``.ply``/``.npy``/``.npz``, read in file order, never re-indexed),
else the template file's, else the release's ``misc/smpl_tris.npy``, else the model's ``f``;
joints: the model's ``J_regressor`` applied to these vertices; skinning weights, kinematic tree:
the user's SMPL model (:mod:`capenet.data.cape.smpl`).

Clothing vertices: the official test error is measured on a fixed set of SMPL vertices (its
``data/clothing_verts_idx.npy``, in the user's copy of the official code). Given with
``clothing_verts`` (or found at ``<data>/misc/clothing_verts_idx.npy``), it is stored as
``clothing_vertices.npy`` with ``meta.json["clothing_vertices"]``;
:func:`capenet.data.layout.recorded_clothing` reads it back for evaluation.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from cape_addon.core.body import Body, topology_hash

from ..layout import OUTFITS
from .common import check_finite, fail, load_npy
from .meshes import check_faces, load_faces, read_mesh
from .output import BODY_FILE, CLOTHING_FILE
from .release import MISC_CLOTHING, MISC_FACES
from .smpl import SmplModel, build_body, require_model

__all__ = ["BodyAsset", "body_asset", "body_inputs", "clothing_source", "load_clothing_vertices"]

#: the template names that are not files
TEMPLATES = (None, "mean", "mean-minimal", "smpl")


def _template_vertices(template, model: SmplModel, minimal: dict[str, np.ndarray] | None):
    """``(vertices, faces from the template file or None, description)``."""
    if template in (None, "mean", "mean-minimal"):
        if not minimal:
            raise fail("no minimal bodies to average for the template; give --template smpl or a mesh file")
        return np.mean(np.stack(list(minimal.values())), 0), None, "mean minimal body of the converted subjects"
    if template == "smpl":
        if model.v_template is None:
            raise fail(f"{model.path}: no v_template for --template smpl; give --template PATH (.obj/.ply/.npy)")
        return model.v_template, None, f"v_template of {os.path.basename(model.path)}"
    verts, faces = read_mesh(template)
    if verts is None:
        raise fail(f"{template}: no vertices in the template file")
    check_finite(verts, f"{template}: template vertices")
    return verts, faces, os.path.abspath(template)


def _misc_faces(data: str, V: int) -> tuple[np.ndarray, str] | None:
    """The release's own triangle list ``misc/smpl_tris.npy`` (F, 3), when it is there."""
    p = os.path.join(os.fspath(data), MISC_FACES)
    if not os.path.isfile(p):
        return None
    try:
        f = np.load(p, allow_pickle=False)
    except Exception as exc:
        raise fail(f"{p}: not a readable .npy file ({type(exc).__name__}: {exc})") from exc
    return check_faces(f, V, p), os.path.abspath(p)


def _resolve_faces(faces, tmpl_faces, model: SmplModel, V: int, data: str | None = None):
    """The triangle list, first found of: the user's ``faces``, the template file's, the
    release's ``misc/smpl_tris.npy``, the SMPL model's ``f``."""
    if faces is not None:
        if isinstance(faces, (str, os.PathLike)):
            return load_faces(os.fspath(faces), V), os.path.abspath(os.fspath(faces))
        return check_faces(faces, V, "faces"), "array"
    if tmpl_faces is not None:
        return check_faces(tmpl_faces, V, "template faces"), "template file"
    misc = _misc_faces(data, V) if data else None
    if misc is not None:
        return misc
    if model.faces is not None:
        return model.faces, f"f of {os.path.basename(model.path)}"
    raise fail("no triangle list: give --faces PATH (.obj/.ply/.npy of a mesh in the dataset's vertex order, "
               "e.g. the SMPL template; the release's misc/smpl_tris.npy is used when present) or an SMPL model file with f")


def load_clothing_vertices(path: str, n_vertices: int) -> np.ndarray:
    """(K,) sorted unique int32 vertex indices from a clothing-vertex file: an integer index array
    (the official ``clothing_verts_idx.npy``) or a (V,) boolean mask."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise fail(f"{path}: no such file (the clothing-vertex index file, e.g. qianlim/CAPE's data/clothing_verts_idx.npy)")
    a = load_npy(path)
    a = np.asarray(a).reshape(-1) if a.ndim == 2 and 1 in a.shape else np.asarray(a)
    if a.dtype == bool:
        if a.shape != (n_vertices,):
            raise fail(f"{path}: a vertex mask of shape {a.shape}, expected ({n_vertices},)")
        idx = np.flatnonzero(a)
    elif a.dtype.kind in "iu" and a.ndim == 1:
        idx = np.unique(a.astype(np.int64))
    else:
        raise fail(f"{path}: shape {a.shape} {a.dtype}, expected (K,) integer vertex indices or a ({n_vertices},) bool mask")
    if len(idx) == 0 or idx[0] < 0 or idx[-1] >= n_vertices:
        raise fail(f"{path}: vertex indices outside the {n_vertices} vertices of the dataset (or none)")
    return idx.astype(np.int32)


def clothing_source(clothing_verts, data: str):
    if clothing_verts:
        return os.path.abspath(os.fspath(clothing_verts))
    p = os.path.join(data, MISC_CLOTHING)
    return os.path.abspath(p) if os.path.isfile(p) else None


def body_inputs(faces, smpl_model, template, clothing_src) -> tuple[dict, list[str], bool]:
    """What of the body asset's inputs goes into a conversion's fingerprint: ``(options, files
    that exist, whether they can be fingerprinted at all)`` (an in-memory array or model cannot)."""
    path = lambda p: os.path.abspath(p) if isinstance(p, (str, os.PathLike)) else None  # noqa: E731
    options = {"faces": path(faces), "smpl_model": path(smpl_model), "clothing_verts": clothing_src,
               "template": template if template in TEMPLATES else os.path.abspath(template)}
    files = [p for p in (faces, smpl_model, template, clothing_src) if isinstance(p, (str, os.PathLike)) and os.path.isfile(p)]
    return options, files, not isinstance(faces, np.ndarray) and not isinstance(smpl_model, SmplModel)


@dataclass
class BodyAsset:
    """The body asset of a conversion and where its parts came from."""

    body: Body
    model: SmplModel
    template: str  # where the vertices came from
    faces_source: str
    clothing: np.ndarray | None  # (K,) int32 clothing vertices
    clothing_source: str | None

    def save(self, folder: str) -> None:
        self.body.save(os.path.join(folder, BODY_FILE))
        if self.clothing is not None:
            np.save(os.path.join(folder, CLOTHING_FILE), self.clothing)

    def meta(self, layout: str, fps: float) -> dict:
        """The entries of meta.json that every conversion writes."""
        return {"source": "cape", "cape_layout": layout, "vertex_count": int(self.body.n_vertices),
                "topology_hash": topology_hash(self.body.faces), "outfits": list(OUTFITS), "fps": float(fps),
                "body": BODY_FILE, "frame": "smpl (Y up, facing +Z)", "template": self.template,
                "faces_source": self.faces_source, "smpl_model": os.path.basename(self.model.path),
                "clothing_vertices": None if self.clothing is None else
                {"file": CLOTHING_FILE, "count": int(len(self.clothing)), "source": self.clothing_source}}


def body_asset(smpl_model, V: int, of_what: str, *, template, faces, data: str, clothing_src: str | None,
               minimal: dict[str, np.ndarray] | None = None) -> BodyAsset:
    """The body asset of a dataset of ``V`` vertices (``of_what`` names what has them, for the
    vertex-count error): see the module doc."""
    model = require_model(smpl_model)
    if model.n_vertices != V:
        raise fail(f"{model.path}: vertex count mismatch: the SMPL model has {model.n_vertices} vertices, {of_what} {V}")
    verts, tmpl_faces, body_desc = _template_vertices(template, model, minimal)
    F, faces_desc = _resolve_faces(faces, tmpl_faces, model, V, data)
    body = build_body(verts, F, model, "body")
    clothing = load_clothing_vertices(clothing_src, V) if clothing_src else None
    return BodyAsset(body, model, body_desc, faces_desc, clothing, clothing_src)
