"""The output folder of a conversion: the fingerprint of its inputs (a conversion whose inputs and
options are unchanged is skipped), and staging (everything is written into a temporary sub-folder
and moved into place at the end, so a failed conversion leaves a previous dataset untouched)."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from typing import Callable, Iterable, Mapping

from .common import PHASES, fail

__all__ = ["BODY_FILE", "MINIMAL_FILE", "CLOTHING_FILE", "fingerprint", "up_to_date", "check_out", "staging"]

BODY_FILE = "body.npz"
MINIMAL_FILE = "minimal_bodies.npz"
CLOTHING_FILE = "clothing_vertices.npy"
#: the staging sub-folder (its name kept from the single-module reader, whose leftovers it replaces)
_PARTIAL = ".cape_reader.partial"


def _stat_digest(paths: Iterable[str]) -> str:
    h = hashlib.sha256()
    for p in paths:
        try:
            st = os.stat(p)
            h.update(f"{os.path.abspath(p)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p}\0missing\n".encode())
    return h.hexdigest()


def fingerprint(options: Mapping, files: Iterable[str]) -> str:
    """SHA-256 of the options (JSON) and of the files' names, sizes and modification times."""
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()
                          + _stat_digest(files).encode()).hexdigest()


def _outputs_present(out: str) -> bool:
    names = ["meta.json", BODY_FILE] + [f"{ph}_{a}.npy" for ph in PHASES for a in ("disp", "pose", "rot", "clo_label", "seq")]
    return all(os.path.isfile(os.path.join(out, n)) for n in names)


def _reusable(out: str, fp: str) -> dict | None:
    """The meta of a complete conversion in ``out`` whose fingerprint is ``fp``, else None."""
    mp = os.path.join(out, "meta.json")
    if not (os.path.isfile(mp) and _outputs_present(out)):
        return None
    try:
        with open(mp) as fh:
            meta = json.load(fh)
    except (OSError, ValueError):
        return None
    rec = meta.get("clothing_vertices")
    if rec and not os.path.isfile(os.path.join(out, rec["file"])):
        return None
    return meta if meta.get("conversion", {}).get("fingerprint") == fp else None


def up_to_date(out: str, options: Mapping, files: Iterable[str], *, reuse: bool = True,
               log: Callable[[str], None] | None = None) -> tuple[str, dict | None]:
    """``(fingerprint of the inputs, the meta of ``out`` when it was converted from the same
    inputs and ``reuse`` allows reusing it, else None)``. The one reuse check of every converter."""
    fp = fingerprint(options, files)
    meta = _reusable(os.fspath(out), fp) if reuse else None
    if meta is not None and log:
        ph = meta.get("phases", {})
        log(f"{out} is up to date ({ph.get('train', {}).get('frames')} train, {ph.get('test', {}).get('frames')} test frames)")
    return fp, meta


def check_out(data: str, out: str) -> None:
    out = os.fspath(out)
    if os.path.realpath(out) == os.path.realpath(data):
        raise fail(f"{out}: the output folder must not be the data folder")
    if os.path.exists(out) and not os.path.isdir(out):
        raise fail(f"{out}: exists and is not a folder")


def _commit(tmp: str, out: str) -> None:
    names = os.listdir(tmp)
    for name in sorted(names, key=lambda n: n == "meta.json"):  # meta.json last
        os.replace(os.path.join(tmp, name), os.path.join(out, name))
    os.rmdir(tmp)
    stale = os.path.join(out, CLOTHING_FILE)
    if CLOTHING_FILE not in names and os.path.isfile(stale):
        os.remove(stale)  # a previous conversion's; the new meta.json records none


@contextlib.contextmanager
def staging(data: str, out: str):
    """A fresh staging folder inside ``out`` to write into; its files replace ``out``'s when the
    block ends without an error, and it is removed when the block fails."""
    out = os.fspath(out)
    check_out(data, out)
    os.makedirs(out, exist_ok=True)
    tmp = os.path.join(out, _PARTIAL)
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        yield tmp
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
