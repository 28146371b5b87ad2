"""The raw CAPE release: its sequence folders, outfits, minimal bodies and frame files.

Layout (``layout="raw"``)::

    <data>/sequences/<subject>/<outfit>_<motion>/<outfit>_<motion>.<frame:06d>.npz
        pose (72,) SMPL axis-angle, v_cano (V, 3) clothed body unposed to the canonical pose,
        v_posed (V, 3), transl (3,)            -- only pose and v_cano are read
    <data>/minimal_body_shape/<subject>/<subject>_minimal.npy     (V, 3) canonical pose
    <data>/misc/smpl_tris.npy       (F, 3) the triangle list (used for body.npz when present)
    <data>/misc/subj_genders.pkl    {subject: "male" | "female"} (read for --gender)

A sequence is one folder of one subject: its id is ``"<subject>/<outfit>_<motion>"``. Frame files
are the folder's files named ``<anything>.<digits>.npz``, ordered by the number; the first and last
``drop`` (2) are dropped (the official ``cut_first``: CAPE's redundant A-poses).

Outfits: the folder name's prefix up to the first underscore, in CAPE's one-hot order
``shortlong, shortshort, longshort, longlong``. The release also has other garments (e.g.
``blazerlong``, ``poloshort``, ``shirtshort``); like the official packing, which takes the four
types only, their folders are left out unless ``outfit_map`` maps them (``{"poloshort":
"shortshort"}``).
"""
from __future__ import annotations

import os
import re
import zipfile
from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from cape_addon.core.body import smpl_pose_to_rotmats
from cape_addon.core.npzio import npy_header

from ..layout import OUTFITS
from .common import CapeDataError, check_finite, csv_list, fail, load_npy

__all__ = ["DROP_FRAMES", "RawSequence", "parse_outfit_map", "outfit_of", "scan_raw", "skipped_outfits",
           "outfit_summary", "load_minimal_bodies", "read_frame", "probe_frame", "rodrigues_flat"]

#: frames dropped at each end of a sequence: the official configs' cut_first = 2, applied to both
#: ends of the sorted frame list (lib/prep_data.py), before broken frames are skipped
DROP_FRAMES = 2
FRAME_KEYS = ("pose", "v_cano")  # the keys read; v_posed and transl are not needed
FRAME_RE = re.compile(r"^(?P<stem>.+)\.(?P<frame>\d+)\.npz$")
#: files of the release's misc/ folder that are read
MISC_FACES = os.path.join("misc", "smpl_tris.npy")
MISC_GENDERS = os.path.join("misc", "subj_genders.pkl")
#: the official code's clothing-vertex index file (qianlim/CAPE data/clothing_verts_idx.npy: the
#: SMPL vertices its test error is measured on, head, fingers and toes left out); found here in
#: the release's misc/ when the user put it there, else given with --clothing-verts
MISC_CLOTHING = os.path.join("misc", "clothing_verts_idx.npy")


# ======================================================================== outfits
def parse_outfit_map(spec) -> dict[str, str | None]:
    """``{"blazerlong": "longlong", "jerseyshort": None}`` from a dict, ``"a=b,c=skip"`` or a
    list of such strings. ``None``/``"skip"`` skips those folders."""
    if spec is None:
        return {}
    items: list[tuple[str, str | None]] = []
    if isinstance(spec, Mapping):
        items = list(spec.items())
    else:
        parts = [spec] if isinstance(spec, str) else list(spec)
        for part in parts:
            for tok in str(part).split(","):
                tok = tok.strip()
                if not tok:
                    continue
                if "=" not in tok:
                    raise fail(f"outfit map entry {tok!r} is not NAME=OUTFIT (OUTFIT one of {', '.join(OUTFITS)} or skip)")
                k, v = tok.split("=", 1)
                items.append((k, v))
    out: dict[str, str | None] = {}
    for k, v in items:
        k = str(k).strip().lower()
        v = None if v is None else str(v).strip().lower()
        if v in (None, "", "skip", "none"):
            out[k] = None
        elif v in OUTFITS:
            out[k] = v
        else:
            raise fail(f"outfit map {k}={v}: {v!r} is not one of {', '.join(OUTFITS)} (or skip)")
    return out


def outfit_of(folder: str, outfit_map: Mapping[str, str | None] | None = None, where: str | None = None):
    """Outfit of a sequence folder name ``<outfit>_<sequence>``.

    Returns:
        ``(index into OUTFITS or None when mapped to skip, prefix as found, motion name)``.
    Raises:
        CapeDataError for a name without an outfit prefix or an unknown prefix.
    """
    where = where or folder
    prefix, sep, motion = folder.partition("_")
    if not sep or not prefix or not motion:
        raise fail(f"{where}: cannot read the outfit from folder name {folder!r} (expected <outfit>_<sequence>, e.g. longlong_ATUsquat)")
    mapping: dict[str, str | None] = {o: o for o in OUTFITS}
    mapping.update(outfit_map or {})
    key = prefix.lower()
    if key not in mapping:
        raise fail(
            f"{where}: unknown outfit {prefix!r} (known: {', '.join(OUTFITS)}); map it with "
            f"--outfit-map {key}=<outfit> or leave it out with --outfit-map {key}=skip")
    target = mapping[key]
    return (None if target is None else OUTFITS.index(target)), prefix, motion


# ======================================================================== raw scan
@dataclass
class RawSequence:
    """One sequence folder of the raw release (frames listed, not loaded)."""

    subject: str
    folder: str  # "<outfit>_<sequence>"
    outfit: int  # index into OUTFITS
    outfit_prefix: str  # the folder's prefix as found (e.g. "blazerlong" when mapped)
    motion: str
    files: list[str]  # frame files kept, in frame order (first/last `drop` removed)
    frames: list[int]  # their frame numbers
    n_release: int  # frame files found in the folder
    n_bad: int = 0  # of the kept frames, how many were skipped as unreadable or corrupt

    @property
    def name(self) -> str:
        return f"{self.subject}/{self.folder}"

    @property
    def n_frames(self) -> int:
        return len(self.files)

    @property
    def info(self) -> dict:
        return {"subject": self.subject, "folder": self.folder, "outfit": OUTFITS[self.outfit],
                "outfit_folder": self.outfit_prefix, "motion": self.motion,
                "first_frame": self.frames[0], "last_frame": self.frames[-1],
                "frames_in_release": self.n_release, **({"bad_frames_skipped": self.n_bad} if self.n_bad else {})}


def _numbered_frames(fdir: str) -> list[tuple[int, str]]:
    """``[(frame number, file name)]`` of a sequence folder's frame files, sorted by number."""
    return sorted((int(m.group("frame")), fn) for fn in os.listdir(fdir) if (m := FRAME_RE.match(fn)))


def _scan_folder(sdir: str, subject: str, folder: str, omap: Mapping[str, str | None], drop: int):
    """A :class:`RawSequence` of one sequence folder, or the ``{"sequence", "reason"[, "outfit"]}``
    entry of a folder left out."""
    fdir = os.path.join(sdir, folder)
    numbered = _numbered_frames(fdir)
    left_out = {"sequence": f"{subject}/{folder}"}
    if not numbered:
        return dict(left_out, reason="no <name>.<frame>.npz files")
    prefix, sep, rest = folder.partition("_")
    if not (sep and prefix and rest):
        return dict(left_out, reason="no <outfit>_ prefix in the folder name")
    if prefix.lower() not in OUTFITS and prefix.lower() not in omap:
        # the official packing takes the four outfit types only; other garments
        # (blazerlong, poloshort, shirtshort, ...) are left out unless mapped
        return dict(left_out, reason=f"outfit {prefix} is not one of the four types", outfit=prefix)
    outfit, prefix, motion = outfit_of(folder, omap, where=fdir)
    if outfit is None:
        return dict(left_out, reason=f"outfit {prefix} mapped to skip")
    for (a, fa), (b, fb) in zip(numbered, numbered[1:]):
        if a == b:
            raise fail(f"{fdir}: two files for frame {a}: {fa}, {fb}")
    kept = numbered[drop:len(numbered) - drop] if drop > 0 else numbered
    if not kept:
        return dict(left_out, reason=f"only {len(numbered)} frames")
    return RawSequence(subject, folder, outfit, prefix, motion, [os.path.join(fdir, fn) for _, fn in kept],
                       [n for n, _ in kept], len(numbered))


def _subject_folders(data: str, subjects) -> tuple[str, list[str]]:
    """``(<data>/sequences, the subject folders to scan)``, checked."""
    if not os.path.isdir(data):
        raise fail(f"{data}: no such folder")
    root = os.path.join(data, "sequences")
    if not os.path.isdir(root):
        raise fail(f"{data}: missing folder sequences/ (the raw CAPE release has sequences/<subject>/<outfit>_<sequence>/*.npz; "
                   f"for the packed training files use --packed)")
    found = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
    want = csv_list(subjects)
    if want:
        unknown = [s for s in want if s not in found]
        if unknown:
            raise fail(f"{root}: no subject folder {', '.join(unknown)} (found: {', '.join(found) or 'none'})")
        found = [s for s in found if s in want]
    return root, found


def scan_raw(data: str, subjects=None, outfit_map=None, drop: int = DROP_FRAMES):
    """List the sequences of a raw CAPE release.

    Args:
        data: the release folder (holds ``sequences/`` and ``minimal_body_shape/``).
        subjects: subject folder names to keep (default all).
        outfit_map: see :func:`parse_outfit_map`.
        drop: frames dropped at each end of every sequence.
    Returns:
        ``(sequences, skipped)``: a list of :class:`RawSequence` sorted by id, and a list of
        ``{"sequence", "reason"}`` for folders left out (no frame files, too short, an outfit mapped
        to skip, or an outfit other than the four types and not in ``outfit_map``: those also
        carry ``"outfit"``, the folder's prefix; see :func:`skipped_outfits`).
    """
    root, found = _subject_folders(os.fspath(data), subjects)
    omap = parse_outfit_map(outfit_map)
    seqs: list[RawSequence] = []
    skipped: list[dict] = []
    for subject in found:
        sdir = os.path.join(root, subject)
        for folder in sorted(os.listdir(sdir)):
            if os.path.isdir(os.path.join(sdir, folder)):
                got = _scan_folder(sdir, subject, folder, omap, drop)
                (seqs if isinstance(got, RawSequence) else skipped).append(got)
    if not seqs:
        raise fail(f"{root}: no sequences found (expected <subject>/<outfit>_<sequence>/<sequence>.<frame:06d>.npz"
                   + (f"; left out: {len(skipped)} folders, e.g. {skipped[0]['sequence']}: {skipped[0]['reason']}" if skipped else "") + ")")
    return seqs, skipped


def skipped_outfits(skipped: Iterable[dict]) -> dict[str, int]:
    """``{outfit prefix: folders}`` of the folders :func:`scan_raw` left out for their outfit."""
    return dict(sorted(Counter(s["outfit"] for s in skipped if s.get("outfit")).items()))


def outfit_summary(counts: Mapping[str, int]) -> str:
    n = sum(counts.values())
    return (f"left out {n} sequence folder{'s' if n != 1 else ''} of other outfits ("
            + ", ".join(f"{k} {v}" for k, v in counts.items()) + "); --outfit-map NAME=OUTFIT maps them")


def load_minimal_bodies(data: str, subjects: Iterable[str]) -> dict[str, np.ndarray]:
    """``{subject: (V, 3) float64}`` from ``minimal_body_shape/<s>/<s>_minimal.npy``; checks
    shapes, finiteness and one vertex count for all."""
    base = os.path.join(os.fspath(data), "minimal_body_shape")
    if not os.path.isdir(base):
        raise fail(f"{data}: missing folder minimal_body_shape/ (expected minimal_body_shape/<subject>/<subject>_minimal.npy)")
    out: dict[str, np.ndarray] = {}
    V = None
    for s in subjects:
        p = os.path.join(base, s, f"{s}_minimal.npy")
        if not os.path.isfile(p):
            raise fail(f"{p}: missing minimal body of subject {s}")
        v = load_npy(p)
        if v.ndim != 2 or v.shape[1] != 3:
            raise fail(f"{p}: minimal body has shape {v.shape}, expected (V, 3)")
        check_finite(v, p)
        if V is not None and v.shape[0] != V:
            first = next(iter(out))
            raise fail(f"{p}: vertex count mismatch: {v.shape[0]} vertices, the minimal body of {first} has {V}")
        V = v.shape[0]
        out[s] = v.astype(np.float64)
    return out


def read_frame(path: str, n_vertices: int | None = None, subject: str | None = None):
    """``(pose (72,) float64, v_cano (V, 3) float64)`` of one raw frame file, checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise fail(f"{path}: missing key {', '.join(missing)} (the file has: {', '.join(sorted(z.files)) or 'nothing'})")
            pose = np.asarray(z["pose"], dtype=np.float64)
            v = np.asarray(z["v_cano"], dtype=np.float64)
    except CapeDataError:
        raise
    except Exception as exc:  # BadZipFile, object arrays, truncated files
        raise fail(f"{path}: not a readable frame file ({type(exc).__name__}: {exc})") from exc
    if pose.size != 72:
        raise fail(f"{path}: pose has {pose.size} values, expected 72 (SMPL axis-angle)")
    pose = pose.reshape(72)
    if v.ndim != 2 or v.shape[1] != 3:
        raise fail(f"{path}: v_cano has shape {v.shape}, expected (V, 3)")
    if n_vertices is not None and v.shape[0] != n_vertices:
        who = f"the minimal body of {subject}" if subject else "the dataset"
        raise fail(f"{path}: vertex count mismatch: v_cano has {v.shape[0]} vertices, {who} has {n_vertices}")
    check_finite(pose, f"{path}: pose")
    check_finite(v, f"{path}: v_cano")
    return pose, v


def probe_frame(path: str, n_vertices: int | None = None, subject: str | None = None) -> str | None:
    """The defect of a raw frame file found without reading its vertices, or None: not a zip
    (truncated, not written to the end), a missing key, unexpected shapes or dtypes, a vertex
    count other than the subject's, a non-finite pose. (What it cannot see, e.g. a NaN vertex or a
    damaged compressed member, :func:`read_frame` finds while converting.)"""
    try:
        with zipfile.ZipFile(path) as zf:
            members = {n[:-4] if n.endswith(".npy") else n: n for n in zf.namelist()}
            missing = [k for k in FRAME_KEYS if k not in members]
            if missing:
                return f"missing key {', '.join(missing)} (the file has: {', '.join(sorted(members)) or 'nothing'})"
            with zf.open(members["pose"]) as fh:
                pose = np.lib.format.read_array(fh, allow_pickle=False)
            with zf.open(members["v_cano"]) as fh:
                shape, _, dtype = npy_header(fh)
    except Exception as exc:  # BadZipFile, truncated headers, object arrays
        return f"not a readable frame file ({type(exc).__name__}: {exc})"
    if pose.dtype.kind not in "fiu" or pose.size != 72:
        return f"pose has {pose.size} values of type {pose.dtype}, expected 72 (SMPL axis-angle)"
    if not np.isfinite(pose).all():
        return "pose contains NaN or infinity"
    if dtype.kind not in "fiu" or len(shape) != 2 or shape[1] != 3:
        return f"v_cano has shape {shape} ({dtype}), expected (V, 3) numbers"
    if n_vertices is not None and shape[0] != n_vertices:
        who = f"the minimal body of {subject}" if subject else "the dataset"
        return f"vertex count mismatch: v_cano has {shape[0]} vertices, {who} has {n_vertices}"
    return None


def rodrigues_flat(pose: np.ndarray) -> np.ndarray:
    """(T, 72) SMPL axis-angle → (T, 216) float64: the 24 rotation matrices, row-major."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1, 72)
    return smpl_pose_to_rotmats(p, np.eye(3)).reshape(len(p), 216)
