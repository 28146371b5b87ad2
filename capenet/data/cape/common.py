"""What every part of the CAPE reader shares: its error, and small checked readers of the user's files."""
from __future__ import annotations

import numpy as np

#: the phases of a CAPE release (its own train/test split; training holds out validation frames)
PHASES = ("train", "test")


class CapeDataError(ValueError):
    """A defect of the user's CAPE data or model files; the message names the file."""


def fail(msg: str) -> CapeDataError:
    """A :class:`CapeDataError` of ``msg`` on one line (to raise)."""
    return CapeDataError(" ".join(str(msg).split()))


def check_finite(a: np.ndarray, what: str) -> None:
    if not np.isfinite(a).all():
        raise fail(f"{what} contains NaN or infinity")


def load_npy(path: str, mmap: bool = False) -> np.ndarray:
    """An .npy file of the user's (no pickle; memory-mapped read-only with ``mmap``), or a one-line
    error naming it."""
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as exc:
        raise fail(f"{path}: not a readable .npy file ({type(exc).__name__}: {exc})") from exc


def csv_list(values) -> list[str] | None:
    """``["a", "b", "c"]`` from ``"a,b"``, ``["a,b", "c"]``; None stays None."""
    if values is None:
        return None
    if isinstance(values, str):
        values = [values]
    return [t.strip() for v in values for t in str(v).split(",") if t.strip()]
