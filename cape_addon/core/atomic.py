"""Outputs that survive a kill half-way (pure Python, no bpy).

Every file or folder the project writes over a previous version (Alembic, .blend, bundles,
datasets, checkpoints, caches) is written under a temporary name beside the target and renamed
onto it only once it is complete, so a crash, a kill or a failed writer leaves the previous
version intact and no partial file under the real name.
"""
from __future__ import annotations

import os
import shutil
import uuid
from contextlib import contextmanager


def temporary_name(path: str) -> str:
    """A unique, hidden name in ``path``'s folder with the same extension (writers such as
    Blender's Alembic exporter insist on it): ``folder/.name.<random>.ext``."""
    folder, name = os.path.split(os.path.abspath(os.fspath(path)))
    stem, ext = os.path.splitext(name)
    return os.path.join(folder, f".{stem}.{uuid.uuid4().hex[:12]}{ext}")


def _remove(p: str) -> None:
    if os.path.isdir(p) and not os.path.islink(p):
        shutil.rmtree(p, ignore_errors=True)
    elif os.path.lexists(p):
        os.remove(p)


def why_not_writable(path: str) -> str | None:
    """Why an output ``path`` cannot be written the way :func:`replaced` writes it, or None:
    a temporary file is created (and removed at once) in its folder, or, where the folder does
    not exist yet, in the nearest folder above it (where the missing ones would be made). The
    probe, not permission bits: they do not tell for root, read-only mounts or /proc."""
    import tempfile

    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(path):
        return f"{path} is a folder: give a file name"
    if os.path.lexists(path) and not os.path.isfile(path):
        return f"{path} is not a regular file"
    up = os.path.dirname(path)
    while not os.path.exists(up):
        up = os.path.dirname(up)
    if not os.path.isdir(up):
        return f"{path} lies under the file {up}, not a folder"
    try:
        fd, probe = tempfile.mkstemp(dir=up, prefix=".cape-probe-")
    except OSError as exc:
        return f"cannot write in {up} ({exc.strerror or exc})"
    os.close(fd)
    os.remove(probe)
    return None


@contextmanager
def replaced(path: str, what: str = "output"):
    """Yield a temporary path beside ``path`` to write a file or a folder to; on a clean exit it
    replaces ``path`` (one rename for a file; for a folder the old one is moved aside first),
    on an error (or when the writer wrote nothing) it is removed and ``path`` is untouched.

    Raises:
        OSError: where the writer left nothing (or an empty file) under the temporary name.
    """
    path = os.path.abspath(os.fspath(path))
    tmp = temporary_name(path)
    try:
        yield tmp
        if not os.path.lexists(tmp) or (os.path.isfile(tmp) and os.path.getsize(tmp) == 0):
            raise OSError(f"the {what} was not written to {path}")
        if os.path.isdir(tmp) and os.path.isdir(path):
            old = temporary_name(path)
            os.replace(path, old)
            os.replace(tmp, path)
            _remove(old)
        else:
            os.replace(tmp, path)
    finally:
        for p in (tmp, tmp + "1"):  # Blender keeps a backup ("save versions") next to a .blend it overwrites
            if os.path.lexists(p):
                _remove(p)
