"""Corrupt frames of a raw release: every frame is checked before anything is written
(:func:`capenet.data.cape.release.probe_frame`), and what only a full read finds (a NaN vertex, a
damaged member) is caught while writing. Like the official packing, which skips and lists the
frames it cannot load, such frames are skipped; they are counted in ``meta.json["bad_frames"]``
(count, files, reasons), and the conversion fails, naming the first, only when they are more than
``max_bad_frames`` (default 1 %) of the frames."""
from __future__ import annotations

import os
from dataclasses import replace
from typing import Callable, Mapping

from .common import fail
from .release import RawSequence, probe_frame

__all__ = ["MAX_BAD_FRAMES", "probe_all", "reason", "fraction", "check_bad", "bad_record", "drop_bad"]

#: default largest fraction of unreadable/corrupt frames that is skipped rather than fatal
MAX_BAD_FRAMES = 0.01


def probe_all(seqs: list[RawSequence], V: int, log: Callable[[str], None] | None = None) -> dict[str, str]:
    """``{frame file: defect}`` of the frames :func:`probe_frame` finds defective."""
    bad: dict[str, str] = {}
    for k, s in enumerate(seqs):
        for f in s.files:
            why = probe_frame(f, V, s.subject)
            if why:
                bad[f] = why
        if log and ((k + 1) % 50 == 0 or k + 1 == len(seqs)):
            log(f"checked {k + 1}/{len(seqs)} sequences: {len(bad)} unreadable frames")
    return bad


def reason(path: str, exc: Exception) -> str:
    msg = str(exc)
    return msg[len(path) + 2:] if msg.startswith(f"{path}: ") else msg


def fraction(value) -> float:
    """A fraction from 0.01, "0.01" or "1%"."""
    try:
        text = str(value).strip()
        f = float(text[:-1]) / 100.0 if text.endswith("%") else float(text)
    except ValueError as exc:
        raise fail(f"max bad frames {value!r} is not a fraction (e.g. 0.01 or 1%)") from exc
    if not 0.0 <= f <= 1.0:
        raise fail(f"max bad frames {value!r} is not a fraction in [0, 1]")
    return f


def check_bad(bad: Mapping[str, str], total: int, max_bad: float) -> None:
    """Fail when more than ``max_bad`` of the ``total`` frames are bad; names the first bad frame."""
    if bad and len(bad) > max_bad * total:
        first, why = next(iter(bad.items()))
        raise fail(f"{len(bad)} of {total} frames ({100 * len(bad) / max(total, 1):.3g} %) are unreadable or corrupt, "
                   f"more than --max-bad-frames {max_bad:g} ({100 * max_bad:g} %) skips; the first: {first}: {why}"
                   + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""))


def bad_record(bad: Mapping[str, str], total: int, max_bad: float, data: str) -> dict:
    return {"count": len(bad), "of_frames": int(total), "max_fraction": float(max_bad),
            "files": [{"file": os.path.relpath(p, data), "reason": r} for p, r in bad.items()]}


def drop_bad(seqs: list[RawSequence], bad: Mapping[str, str]) -> tuple[list[RawSequence], list[dict]]:
    """The sequences without their bad frames, and ``skipped`` entries for those left empty."""
    kept, gone = [], []
    for s in seqs:
        keep = [i for i, f in enumerate(s.files) if f not in bad]
        if len(keep) == len(s.files):
            kept.append(s)
        elif keep:
            kept.append(replace(s, files=[s.files[i] for i in keep], frames=[s.frames[i] for i in keep],
                                n_bad=s.n_bad + len(s.files) - len(keep)))
        else:
            gone.append({"sequence": s.name, "reason": "every frame unreadable or corrupt"})
    return kept, gone
