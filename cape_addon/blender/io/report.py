"""Internal errors, told truthfully: an exception that is not one of the add-on's user errors
(:data:`USER_ERRORS`) is a bug. The user gets one short line naming a report file; the file
holds the traceback and the versions a bug report needs (Blender, the extension, onnxruntime,
numpy, Python, the platform).

The add-on's messages go through :mod:`logging`, to the logger ``cape_addon`` and its children
(:func:`logger`); :func:`attach_console` gives it Blender's console (stdout, ``CAPE: message``)
while the add-on is registered: info and up in background mode (a bake's progress in a farm log), warnings and up
in the UI."""
from __future__ import annotations

import itertools
import logging
import os
import platform
import sys
import tempfile
import time
import traceback

from ...core.atomic import replaced
from ...core.bundle import RuntimeMissing
from ...core.console import Console
from ...core.errors import CapeError

#: what the add-on reports as the user's to fix: its own exception types only
USER_ERRORS = (CapeError, RuntimeMissing)

log = logging.getLogger("cape_addon")
_SERIAL = itertools.count(1)


def logger(name: str) -> logging.Logger:
    """The add-on's logger for one part of it, ``cape_addon.<name>`` (the same name whether the
    add-on runs from a checkout or as an installed extension)."""
    return log.getChild(name)


def attach_console(background: bool) -> None:
    """Give the ``cape_addon`` logger one console handler (none is added twice), at info in
    background mode and at warning in the UI; records do not also reach the root logger."""
    detach_console()
    log.addHandler(Console("CAPE"))
    log.setLevel(logging.INFO if background else logging.WARNING)
    log.propagate = False


def detach_console() -> None:
    for h in [h for h in log.handlers if isinstance(h, Console)]:
        log.removeHandler(h)
    log.propagate = True


def reports_dir() -> str:
    return os.path.join(tempfile.gettempdir(), "cape_clothing_reports")


def _versions() -> list[str]:
    out = []
    try:
        import bpy

        out.append(f"Blender {bpy.app.version_string} ({'background' if bpy.app.background else 'UI'})")
    except Exception:  # noqa: BLE001 (a report must never fail)
        out.append("Blender: not importable")
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the add-on (<it>/blender/io/)
    version = "unknown"
    for cand in (os.path.join(here, "blender_manifest.toml"), os.path.join(os.path.dirname(here), "blender_manifest.toml")):
        if os.path.isfile(cand):
            for line in open(cand, encoding="utf-8"):
                if line.startswith("version"):
                    version = line.split("=", 1)[1].strip().strip('"')
                    break
            break
    out.append(f"CAPE Clothing {version} ({here})")
    try:
        import onnxruntime

        out.append(f"onnxruntime {onnxruntime.__version__}")
    except Exception:  # noqa: BLE001
        out.append("onnxruntime: not importable")
    import numpy

    out += [f"numpy {numpy.__version__}", f"Python {sys.version.split()[0]}", f"{platform.platform()}"]
    return out


def internal_error(exc: BaseException, where: str) -> str:
    """Write ``exc``'s report and return the line for the user: "CAPE internal error …: details
    in <file>"."""
    folder = reports_dir()
    path = os.path.join(folder, f"cape-error-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{next(_SERIAL)}.txt")
    try:
        os.makedirs(folder, exist_ok=True)
        with replaced(path, "error report") as tmp, open(tmp, "w", encoding="utf-8") as fh:
            fh.write(f"CAPE Clothing internal error in {where}, {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
            fh.write("\n".join(_versions()) + "\n\n")
            fh.write("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    except OSError as io:  # the report itself cannot be written: the traceback goes to the log
        log.error("internal error in %s (no report file: %s)", where, io, exc_info=exc)
        return f"CAPE internal error in {where} (a bug, not your input): {type(exc).__name__}: {exc}"
    log.error("internal error in %s: %s: %s (report %s)", where, type(exc).__name__, exc, path)
    return f"CAPE internal error in {where} (a bug, not your input): details in {path}"
