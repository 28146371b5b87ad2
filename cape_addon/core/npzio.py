"""Byte-for-byte reproducible ``.npz`` files (numpy only).

``numpy.savez`` stamps every member with the current time, so two runs that store the same
arrays give different files. This writer fixes the timestamp, the member order and the
compression so that regenerated assets diff cleanly in git.
"""
from __future__ import annotations

import io
import os
import zipfile

import numpy as np

from .atomic import replaced

_EPOCH = (1980, 1, 1, 0, 0, 0)


def npy_header(fh) -> tuple[tuple, bool, np.dtype]:
    """(shape, fortran_order, dtype) of the ``.npy`` array whose file ``fh`` is at its start,
    from the header alone (nothing of the data is read)."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fh)
    return np.lib.format.read_array_header_2_0(fh)


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], keep_0d: bool = False) -> None:
    """Write ``arrays`` to ``path`` as a compressed npz, deterministically.

    Object arrays are refused (files must load with ``allow_pickle=False``). The file is written
    to a temporary name first and moved into place, so a crash never leaves a half file. A 0-d
    array (a scalar) is stored as a 1-element array, as the committed assets have them, unless
    ``keep_0d`` (pose files: AMASS stores ``mocap_framerate`` and ``gender`` 0-d).
    """
    for name in arrays:
        if np.asarray(arrays[name]).dtype == object:
            raise TypeError(f"{name}: object arrays cannot be stored without pickle")
    with replaced(os.fspath(path), "npz file") as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            a = np.asarray(arrays[name])
            np.lib.format.write_array(buf, a if keep_0d and a.ndim == 0 else np.ascontiguousarray(a), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load every array of an npz file (no pickle) into a plain dict."""
    with np.load(os.fspath(path), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
