"""The user's mesh and triangle-list files: ``.obj``, ``.ply``, ``.npy``, ``.npz``, else trimesh.

OBJ and PLY are read here, not by trimesh, because a CAPE conversion needs the file's own vertex
order and triangle order (the triangle list must fit the dataset's vertices, and the topology hash
of ``body.npz`` is taken over it), and trimesh 5.2 (pinned) does not keep them: it triangulates
quads ``(0, 1, 2), (2, 3, 0)`` and, in a file of mixed polygons, lists triangles, then quads, then
larger polygons; it reads a binary PLY whose face lists differ in length as if all were as long as
the first; it splits an OBJ at ``usemtl`` lines into meshes that each carry every vertex, drops the
trailing vertices no face refers to when the OBJ has texture coordinates, returns no vertices for a
PLY without faces, and silently skips faces of fewer than 3 corners and vertices of fewer than 3
coordinates. The readers below keep the file's vertex order, fan-triangulate every polygon in file
order (``(0, k, k+1)``) and name the file (and, for OBJ, the line) of a defect. Other formats go
through trimesh with processing off.
"""
from __future__ import annotations

import os

import numpy as np

from .common import CapeDataError, fail

__all__ = ["read_mesh", "load_faces", "check_faces"]


def _fan(polygons) -> np.ndarray:
    """(F, 3) int64: each polygon ``(a, b, c, d, ...)`` as the fan ``(a, b, c), (a, c, d), ...``, in order."""
    tris = [(p[0], p[k], p[k + 1]) for p in polygons for k in range(1, len(p) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


# ======================================================================== OBJ
def _read_obj(path: str):
    verts, polygons = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for ln, line in enumerate(fh, 1):
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                if len(tok) < 4:
                    raise fail(f"{path}:{ln}: vertex line with fewer than 3 coordinates")
                verts.append(tok[1:4])
            elif tok[0] == "f":
                try:
                    idx = [int(t.split("/")[0]) for t in tok[1:]]
                except ValueError as exc:
                    raise fail(f"{path}:{ln}: unreadable face line") from exc
                if len(idx) < 3:
                    raise fail(f"{path}:{ln}: face with fewer than 3 vertices")
                polygons.append([i - 1 if i > 0 else len(verts) + i for i in idx])  # negative: relative
    return np.array(verts, dtype=np.float64).reshape(-1, 3), _fan(polygons)


# ======================================================================== PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def _ply_property(tok: list[str], line: bytes, path: str):
    """``(name, dtype)`` or, for a list, ``(name, (count dtype, item dtype))``."""
    try:
        if tok[1] == "list":
            return tok[4], (_PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]])
        return tok[2], _PLY_TYPES[tok[1]]
    except (KeyError, IndexError) as exc:
        raise fail(f"{path}: unsupported PLY property line {line.strip()!r}") from exc


def _ply_header(fh, path: str):
    """``(format, [(element, count, [(property, type)])])`` of an open PLY file, read up to its body."""
    if fh.readline().strip() != b"ply":
        raise fail(f"{path}: not a PLY file")
    fmt, elements = None, []
    while True:
        line = fh.readline()
        if not line:
            raise fail(f"{path}: PLY header without end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            elements[-1][2].append(_ply_property(tok, line, path))
        elif tok[0] == "end_header":
            break
    if fmt not in _PLY_FORMATS:
        raise fail(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _is_list(ptype) -> bool:
    return isinstance(ptype, tuple)


def _ply_ascii_rows(vals: list[bytes], pos: int, count: int, props):
    """``(rows as dicts, position after them)`` of one element of an ascii PLY body."""
    rows = []
    for _ in range(count):
        row = {}
        for pname, ptype in props:
            if _is_list(ptype):
                n = int(vals[pos])
                row[pname] = [int(x) for x in vals[pos + 1:pos + 1 + n]]
                pos += 1 + n
            else:
                row[pname] = float(vals[pos])
                pos += 1
        rows.append(row)
    return rows, pos


def _ply_binary_rows(body: bytes, pos: int, count: int, props, end: str):
    """``(rows, position after them)`` of one element of a binary PLY body: a structured array when
    the element has no list property, else dicts of its list properties (the others skipped)."""
    if not any(_is_list(t) for _, t in props):
        dt = np.dtype([(p, end + t) for p, t in props])
        return np.frombuffer(body, dt, count, pos), pos + dt.itemsize * count
    rows = []
    for _ in range(count):
        row = {}
        for pname, ptype in props:
            if _is_list(ptype):
                ct, it = np.dtype(end + ptype[0]), np.dtype(end + ptype[1])
                n = int(np.frombuffer(body, ct, 1, pos)[0])
                pos += ct.itemsize
                row[pname] = np.frombuffer(body, it, n, pos).astype(np.int64).tolist()
                pos += it.itemsize * n
            else:
                pos += np.dtype(ptype).itemsize
        rows.append(row)
    return rows, pos


def _read_ply(path: str):
    with open(path, "rb") as fh:
        fmt, elements = _ply_header(fh, path)
        body = fh.read()
    vals = body.split() if fmt == "ascii" else None
    end = "<" if fmt == "binary_little_endian" else ">"
    verts = polygons = None
    pos = 0
    for name, count, props in elements:
        if vals is not None:
            rows, pos = _ply_ascii_rows(vals, pos, count, props)
        else:
            rows, pos = _ply_binary_rows(body, pos, count, props, end)
        if name == "vertex" and isinstance(rows, np.ndarray):
            verts = np.stack([rows["x"], rows["y"], rows["z"]], 1).astype(np.float64)
        elif name == "vertex" and vals is not None:
            verts = np.array([[r["x"], r["y"], r["z"]] for r in rows], dtype=np.float64).reshape(-1, 3)
        elif name == "face" and isinstance(rows, list):
            key = next((p for p, t in props if _is_list(t)), None)
            polygons = [r[key] for r in rows] if key else []
    return verts, (None if polygons is None else _fan(polygons))


# ======================================================================== any mesh or array file
def _read_arrays(path: str, ext: str):
    """``(vertices or None, faces or None)`` of an ``.npy`` or ``.npz`` file."""
    if ext == ".npy":
        a = np.load(path, allow_pickle=False)
        if a.ndim != 2 or a.shape[1] != 3:
            raise fail(f"{path}: array has shape {a.shape}, expected (F, 3) faces or (V, 3) vertices")
        if a.dtype.kind in "iu":
            return None, a.astype(np.int64)
        return a.astype(np.float64), None
    with np.load(path, allow_pickle=False) as z:
        f = next((z[k] for k in ("faces", "f") if k in z.files), None)
        v = next((z[k] for k in ("vertices", "v_template", "v") if k in z.files), None)
    return (None if v is None else np.asarray(v, np.float64)), (None if f is None else np.asarray(f).astype(np.int64))


def _read_with_trimesh(path: str, ext: str):
    try:
        import trimesh
    except ImportError as exc:
        raise fail(f"{path}: unsupported mesh format {ext!r} (use .obj, .ply, .npy or .npz)") from exc
    try:
        m = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:
        raise fail(f"{path}: unreadable mesh ({type(exc).__name__}: {exc})") from exc
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def read_mesh(path: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(vertices (V, 3) float64 or None, faces (F, 3) int64 or None)`` of a mesh or array file.

    ``.obj`` and ``.ply`` (ascii or binary) keep the file's vertex order, polygons fan-triangulated
    in file order (see the module doc). ``.npy``: an integer (F, 3) array is a face list, a float
    (V, 3) array a vertex array. ``.npz``: keys ``faces``/``f`` and ``vertices``/``v_template``/``v``.
    Other formats go through trimesh with processing off.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise fail(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".obj":
            return _read_obj(path)
        if ext == ".ply":
            return _read_ply(path)
        if ext in (".npy", ".npz"):
            return _read_arrays(path, ext)
    except CapeDataError:
        raise
    except Exception as exc:
        raise fail(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
    return _read_with_trimesh(path, ext)


def check_faces(faces, n_vertices: int, where: str) -> np.ndarray:
    """(F, 3) int64 triangles of indices into ``n_vertices`` vertices, or an error naming ``where``."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise fail(f"{where}: faces have shape {f.shape}, expected (F, 3) triangles")
    if f.dtype.kind == "f":
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise fail(f"{where}: face indices are not integers")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_vertices:
        raise fail(f"{where}: face index {int(f.min()) if f.min() < 0 else int(f.max())} outside the {n_vertices} vertices "
                   f"of the dataset (the triangle list must use the dataset's vertex order, 0-based)")
    return f


def load_faces(path: str, n_vertices: int | None = None) -> np.ndarray:
    """(F, 3) int64 triangle list from the user's file; when the file also has vertices their
    count must be the dataset's (it is the same vertex order)."""
    verts, faces = read_mesh(path)
    if faces is None:
        raise fail(f"{path}: no faces in the file")
    if n_vertices is None:
        n_vertices = int(faces.max()) + 1 if verts is None else len(verts)
    if verts is not None and len(verts) != n_vertices:
        raise fail(f"{path}: vertex count mismatch: the mesh has {len(verts)} vertices, the dataset {n_vertices} "
                   f"(give a mesh in the dataset's vertex order, e.g. the SMPL template)")
    return check_faces(faces, n_vertices, path)
