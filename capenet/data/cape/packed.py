"""CAPE's packed training files, as the official ``lib/prep_data.py`` writes them.

Layout (``layout="packed"``)::

    <dataset>/<phase>/<phase>_disp.npy (N, V, 3), <phase>_pose.npy (N, 72), <phase>_rot.npy (N, 216),
    <phase>_clo_label.npy (N, 4)         for phase in train, test (the given split is kept)
    <dataset>/stats.txt, <dataset>/broken_frames.txt

or with the same files directly in ``<data>`` (``<data>/train_disp.npy``, ...). Sequence ids come
from a ``<phase>_seq.npy`` sidecar (N,) int next to the phase's files, else from ``stats.txt``
(the official packing lists each phase's sequences there, ``<first> - <last>: <subject> <motion>
<outfit>, <n> frames``; ids ``"<subject>/<outfit>_<motion>"`` as for the raw release), else
pseudo-sequences are cut wherever the outfit label changes or some joint's local rotation jumps
by more than ``pose_jump`` radians (default 0.5 rad, ~29°) between consecutive frames: at 60 fps
real motion stays well below that, while the concatenation of two recordings rarely does. This is
a heuristic (a cut may be missed between two recordings that happen to join smoothly, or added
inside a very fast motion); the ids only group frames, the split itself is the given files'.
``rot`` is recomputed from ``pose``; the stored one is checked against it on CAPE's 14
conditioning joints (differences at the other joints, e.g. a zeroed root, are only reported in
``meta.json``). The frames ``broken_frames.txt`` lists are recorded in ``meta.json["notes"]``.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np

from cape_addon.core.body import CONDITION_JOINTS, SMPL_JOINT_NAMES, smpl_pose_to_rotmats

from ..layout import OUTFITS, SequenceSource
from .common import check_finite, fail, load_npy
from .release import rodrigues_flat

__all__ = ["PACKED_ARRAYS", "STATS_FILE", "BROKEN_FILE", "PackedPhase", "pseudo_sequence_ids", "read_stats_txt",
           "read_broken", "phase_dir", "load_packed_phase", "packed_sources"]

PACKED_ARRAYS = ("disp", "pose", "clo_label")  # required; rot is checked when present


def pseudo_sequence_ids(pose: np.ndarray, clo_label: np.ndarray | None = None, pose_jump: float = 0.5) -> np.ndarray:
    """(N,) int32 pseudo-sequence ids of concatenated frames: a new id wherever some joint's
    local rotation changes by more than ``pose_jump`` radians between consecutive frames (at
    60 fps), or the outfit label changes."""
    p = np.asarray(pose, np.float64).reshape(-1, 72)
    n = len(p)
    if n == 0:
        return np.zeros(0, np.int32)
    cut = np.zeros(n, bool)
    for a in range(1, n, 4096):
        b = min(n, a + 4096)
        R = smpl_pose_to_rotmats(p[a - 1:b], np.eye(3))  # (t+1, 24, 3, 3)
        tr = np.einsum("tjik,tjik->tj", R[1:], R[:-1])  # trace(R_i^T R_{i-1})
        ang = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
        cut[a:b] = ang.max(1) > pose_jump
    if clo_label is not None:
        lab = np.argmax(np.asarray(clo_label), 1)
        cut[1:] |= lab[1:] != lab[:-1]
    return np.cumsum(cut).astype(np.int32)


#: the official packing's files next to the phase folders (lib/prep_data.py writes
#: <dataset>/<phase>/<phase>_{disp,pose,rot,clo_label}.npy, <dataset>/stats.txt and
#: <dataset>/broken_frames.txt)
STATS_FILE = "stats.txt"
BROKEN_FILE = "broken_frames.txt"
_SET_HEAD = re.compile(r"^-+\s*(\w+)\s+SET\s*-+$")
_STATS_SEQ = re.compile(r"^\s*(\d+)\s*-\s*(\d+):\s*(\S+)\s+(\S+)\s+(\S+),\s*(\d+)\s+frames\s*$")


def phase_dir(data: str, phase: str) -> str:
    """``<data>/<phase>`` when it holds the phase's files (the official packing's layout), else ``<data>``."""
    sub = os.path.join(data, phase)
    return sub if os.path.isfile(os.path.join(sub, f"{phase}_disp.npy")) else data


def _sections(path: str):
    """(phase, line) of a file in sections headed ``-----------TRAIN SET-----------``."""
    phase = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            m = _SET_HEAD.match(line.strip())
            if m:
                phase = m.group(1).lower()
            elif phase:
                yield phase, line


def read_stats_txt(path: str) -> dict[str, list[dict]]:
    """The sequences of each phase that the official packing lists in ``stats.txt``: lines
    ``<first> - <last>: <subject> <motion> <outfit>, <n> frames`` (rows 1-based, inclusive) under
    each phase's header. Returns ``{phase: [{"subject", "motion", "outfit", "rows": (start, end)
    0-based, end exclusive, "frames"}]}``."""
    out: dict[str, list[dict]] = {}
    for phase, line in _sections(path):
        m = _STATS_SEQ.match(line)
        if m:
            a, b, subj, motion, outfit, n = m.groups()
            out.setdefault(phase, []).append({"subject": subj, "motion": motion, "outfit": outfit,
                                              "rows": (int(a) - 1, int(b)), "frames": int(n)})
    return out


def read_broken(path: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for phase, line in _sections(path):
        if line.strip().endswith(".npz"):
            out.setdefault(phase, []).append(line.strip())
    return out


def _stats_ids(entries: list[dict], N: int, lab: np.ndarray):
    """``(ids (N,), names)`` from a phase's stats.txt entries, or the reason they do not fit the files."""
    ids = np.zeros(N, np.int32)
    names: list[str] = []
    at = 0
    for e in entries:
        a, b = e["rows"]
        if a != at or b - a != e["frames"] or b > N:
            return f"rows {a + 1} - {b} ({e['frames']} frames) do not follow row {at} within the {N} rows"
        if a == b:
            continue
        if e["outfit"] not in OUTFITS or (lab[a:b] != OUTFITS.index(e["outfit"])).any():
            return f"{e['subject']} {e['motion']}: outfit {e['outfit']} is not the rows' clo_label"
        ids[a:b] = len(names)
        names.append(f"{e['subject']}/{e['outfit']}_{e['motion']}")
        at = b
    if at != N:
        return f"lists {at} rows, the files have {N}"
    return ids, names


def _packed_source(name, disp, pose, a, b, outfit, info, where, chunk=1024) -> SequenceSource:
    def chunks():
        for s in range(a, b, chunk):
            e = min(b, s + chunk)
            d = np.asarray(disp[s:e], np.float32)
            if not np.isfinite(d).all():
                row = s + int(np.argwhere(~np.isfinite(d).reshape(e - s, -1).all(1))[0, 0])
                raise fail(f"{where}: disp contains NaN or infinity (row {row})")
            yield pose[s:e], rodrigues_flat(pose[s:e]), d
    return SequenceSource(name, b - a, outfit, chunks, info)


@dataclass
class PackedPhase:
    """One phase of the packed files, checked: arrays (``disp`` memory-mapped), sequence ids and
    how they were found (``"sidecar"``, ``"stats.txt"`` or ``"pseudo"``), notes for meta.json."""

    disp: np.ndarray  # (N, V, 3)
    pose: np.ndarray  # (N, 72) float64
    clo: np.ndarray  # (N, 4) one-hot float64
    ids: np.ndarray  # (N,) integer sequence ids
    how: str
    paths: dict[str, str]  # {"disp", "pose", "clo_label", "rot", "seq": path}
    names: list[str] | None = None  # sequence names by id (from stats.txt)
    notes: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return int(self.disp.shape[1])


def _phase_paths(data: str, phase: str) -> dict[str, str]:
    base = phase_dir(data, phase)
    paths = {k: os.path.join(base, f"{phase}_{k}.npy") for k in PACKED_ARRAYS + ("rot", "seq")}
    missing = [os.path.relpath(paths[k], data) for k in PACKED_ARRAYS if not os.path.isfile(paths[k])]
    if missing:
        raise fail(f"{data}: missing {', '.join(missing)} (packed CAPE data has <phase>_disp/pose/rot/clo_label.npy for "
                   f"train and test, in <phase>/ folders as the official lib/prep_data.py writes them or directly in "
                   f"the folder; for the raw release leave out --packed)")
    return paths


def _load_arrays(paths: dict[str, str]):
    """``(disp (memory-mapped), pose (N, 72), clo_label (N, 4))`` of a phase, shapes and values checked."""
    disp = load_npy(paths["disp"], mmap=True)
    pose = np.asarray(load_npy(paths["pose"]), np.float64)
    clo = np.asarray(load_npy(paths["clo_label"]), np.float64)
    N = len(pose)
    if disp.ndim != 3 or disp.shape[2] != 3:
        raise fail(f"{paths['disp']}: shape {disp.shape}, expected (N, V, 3)")
    if pose.size != N * 72:
        raise fail(f"{paths['pose']}: shape {pose.shape}, expected (N, 72)")
    pose = pose.reshape(N, 72)
    if clo.shape != (N, len(OUTFITS)):
        raise fail(f"{paths['clo_label']}: shape {clo.shape}, expected ({N}, {len(OUTFITS)}) in the order {', '.join(OUTFITS)}")
    if len(disp) != N:
        raise fail(f"{paths['disp']}: {len(disp)} rows, {os.path.basename(paths['pose'])} has {N}")
    check_finite(pose, paths["pose"])
    check_finite(clo, paths["clo_label"])
    if not (np.isin(clo, (0.0, 1.0)).all() and (clo.sum(1) == 1).all()):
        raise fail(f"{paths['clo_label']}: rows are not one-hot")
    return disp, pose, clo


def _check_rot(paths: dict[str, str], pose: np.ndarray, check_rot: bool, notes: dict) -> None:
    """The stored ``rot`` against ``rodrigues(pose)``: an error at a conditioning joint (with
    ``check_rot``), the other joints that differ recorded in ``notes``."""
    N = len(pose)
    rot = load_npy(paths["rot"], mmap=True)
    if rot.shape[0] != N or int(np.prod(rot.shape[1:])) != 216:
        raise fail(f"{paths['rot']}: shape {rot.shape}, expected ({N}, 216)")
    bad_joints = np.zeros(24, bool)
    for a in range(0, N, 4096):
        r = np.asarray(rot[a:a + 4096], np.float64).reshape(-1, 24, 9)
        check_finite(r, paths["rot"])
        diff = np.abs(r - rodrigues_flat(pose[a:a + 4096]).reshape(-1, 24, 9)).max(2)  # (t, 24)
        bad_joints |= (diff > 1e-3).any(0)
        cond = diff[:, list(CONDITION_JOINTS)]
        if check_rot and (cond > 1e-3).any():
            row, j = np.argwhere(cond > 1e-3)[0]
            raise fail(f"{paths['rot']}: row {a + row} does not match rodrigues({os.path.basename(paths['pose'])}) at joint "
                       f"{SMPL_JOINT_NAMES[CONDITION_JOINTS[j]]} (max difference {cond.max():.3g}); pose and rot "
                       f"disagree, so the pose is not SMPL axis-angle as expected")
    if bad_joints.any():
        notes["rot_differs_from_pose_at"] = [SMPL_JOINT_NAMES[j] for j in np.flatnonzero(bad_joints)]


def _sequence_ids(paths: dict[str, str], pose, clo, stats: list[dict] | None, pose_jump: float, notes: dict):
    """``(ids (N,), how, names or None)``: the sidecar's, else stats.txt's, else pseudo-sequences."""
    N = len(pose)
    if os.path.isfile(paths["seq"]):
        ids = np.asarray(load_npy(paths["seq"])).reshape(-1)
        if len(ids) != N or ids.dtype.kind not in "iu":
            raise fail(f"{paths['seq']}: expected ({N},) integer sequence ids")
        return ids, "sidecar", None
    got = _stats_ids(stats, N, np.argmax(clo, 1)) if stats else None
    if isinstance(got, tuple):
        return got[0], "stats.txt", got[1]
    if isinstance(got, str):
        notes["stats_txt_ignored"] = got
    return pseudo_sequence_ids(pose, clo, pose_jump), "pseudo", None


def load_packed_phase(data: str, phase: str, pose_jump: float, check_rot: bool,
                      stats: list[dict] | None = None) -> PackedPhase:
    """One phase of packed files in ``data`` (its ``<phase>/`` folder or flat), checked."""
    paths = _phase_paths(data, phase)
    disp, pose, clo = _load_arrays(paths)
    notes: dict = {}
    if os.path.isfile(paths["rot"]):
        _check_rot(paths, pose, check_rot, notes)
    ids, how, names = _sequence_ids(paths, pose, clo, stats, pose_jump, notes)
    return PackedPhase(disp, pose, clo, ids, how, paths, names, notes)


def packed_sources(phase: str, p: PackedPhase) -> list[SequenceSource]:
    """The phase's rows as sequences: cut where the sequence id or the outfit changes; named by
    stats.txt, else ``<phase>/seqNNNN`` (sidecar) or ``<phase>/pseudoNNNN``, ``#k`` added to a name
    that comes again."""
    lab = np.argmax(p.clo, 1)
    cut = np.flatnonzero((p.ids[1:] != p.ids[:-1]) | (lab[1:] != lab[:-1])) + 1
    bounds = [0] + cut.tolist() + [len(p.pose)]
    srcs, seen = [], {}
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a == b:
            continue
        base = p.names[int(p.ids[a])] if p.names else f"{phase}/{'seq' if p.how == 'sidecar' else 'pseudo'}{int(p.ids[a]):04d}"
        seen[base] = seen.get(base, 0) + 1
        name = base if seen[base] == 1 else f"{base}#{seen[base]}"
        info = {"rows": [a, b], "ids": p.how, "outfit": OUTFITS[int(lab[a])]}
        srcs.append(_packed_source(name, p.disp, p.pose, a, b, int(lab[a]), info, p.paths["disp"]))
    return srcs
