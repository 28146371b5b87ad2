"""CAPE's packed training layout, shared by every data source.

A dataset folder holds, per phase (``train``, ``val``, ``test``; ``val`` is optional: training
holds out the last training frames where a dataset has none, see ``capenet.data.splits``):

======================  ==============  =====================================================
``<phase>_disp.npy``    (N, V, 3) f4    clothing displacements, metres, body's canonical rest
                                        pose, bundle frame (what the decoder outputs)
``<phase>_pose.npy``    (N, 72) f4      SMPL axis-angle pose, radians, SMPL frame
``<phase>_rot.npy``     (N, 216) f4     the 24 local rotation matrices (row-major) in the body
                                        (bundle) frame; for an SMPL-frame body this is exactly
                                        ``rodrigues(pose)``, as CAPE stores it
``<phase>_clo_label``   (N, 4) f4       outfit one-hot, order of ``meta.json["outfits"]``
``.npy``
``<phase>_seq.npy``     (N,) i4         sequence id of each frame (splits are by sequence)
``<phase>_trans.npy``   (N, 3) f4       root (Pelvis) translation, metres, body (bundle) frame;
                                        optional (a dataset without it reads as zeros)
======================  ==============  =====================================================

The frames of one sequence are contiguous and in time order at ``meta.json["fps"]``, so a
frame's motion window (the poses and translations before it) is the rows before it with the
same sequence id (:func:`cape_addon.core.conditioning.condition_sequence`).

and ``meta.json``: ``{"source", "vertex_count", "topology_hash", "outfits", "fps", "phases":
{phase: {"frames", "sequences": [names]}}, "body": <body asset file name or null>, ...}``.
A dataset may name its clothing vertices (the vertices its error is measured on, e.g. the
official CAPE set): ``meta.json["clothing_vertices"] = {"file": <(K,) int .npy>, ...}``
(:func:`recorded_clothing`); otherwise they are every vertex some garment covers (:func:`coverage`).
The body's rest mesh (template) the displacements are relative to is ``body.npz`` in the folder
(a :class:`cape_addon.core.body.Body` asset) when the source has one body, so that training and
evaluation need nothing else.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

OUTFITS = ("shortlong", "shortshort", "longshort", "longlong")
PHASES = ("train", "val", "test")
ARRAYS = ("disp", "pose", "rot", "clo_label", "seq", "trans")
OPTIONAL = ("seq", "trans")  # CAPE's own packed files have neither


@dataclass
class Sequence:
    """One motion of one outfit instance: T frames."""

    name: str
    pose: np.ndarray  # (T, 72) SMPL axis-angle, radians
    rot: np.ndarray  # (T, 24, 3, 3) local rotations, body frame
    disp: np.ndarray  # (T, V, 3) metres, rest pose, body frame
    outfit: int  # index into OUTFITS
    info: dict = field(default_factory=dict)  # style parameters, motion name, ...
    trans: np.ndarray | None = None  # (T, 3) root translation, metres, body frame (None: zeros)


@dataclass
class SequenceSource:
    """A sequence to write without holding it in memory.

    ``chunks()`` yields ``(pose (t, 72), rot (t, 24, 3, 3) or (t, 216), disp (t, V, 3))``, or
    those and ``trans (t, 3)`` (root translation, metres, body frame; zeros where left out),
    whose lengths add up to ``n_frames``.
    """

    name: str
    n_frames: int
    outfit: int
    chunks: Callable[[], Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]]
    info: dict = field(default_factory=dict)


def source_from_sequence(seq: Sequence) -> SequenceSource:
    """Wrap an in-memory :class:`Sequence`."""
    trans = np.zeros((len(seq.pose), 3)) if seq.trans is None else seq.trans
    return SequenceSource(seq.name, len(seq.pose), seq.outfit, lambda: iter([(seq.pose, seq.rot, seq.disp, trans)]), seq.info)


def write_dataset(out_dir: str, phases: dict[str, list], meta: dict, vertex_count: int | None = None,
                  log: Callable[[str], None] | None = None) -> dict:
    """Write sequences (:class:`Sequence` or streamed :class:`SequenceSource`) in the packed
    layout; returns the full meta written to ``meta.json``.

    Displacements go straight into the ``<phase>_disp.npy`` memmap chunk by chunk; the small
    arrays (pose, rot, labels, ids) are kept in memory (N × 300 floats). Every file is written
    under a temporary name and renamed when complete (``meta.json`` last), so a killed run leaves
    the previous dataset's files, never a partial one.
    """
    from cape_addon.core.atomic import replaced

    if vertex_count is None:
        in_memory = [s for seqs in phases.values() for s in seqs if isinstance(s, Sequence)]
        if not in_memory:
            raise ValueError("write_dataset: give vertex_count for streamed sequences")
        vertex_count = int(in_memory[0].disp.shape[1])
    phases = {ph: [source_from_sequence(s) if isinstance(s, Sequence) else s for s in seqs] for ph, seqs in phases.items()}
    os.makedirs(out_dir, exist_ok=True)
    meta = dict(meta)
    meta["phases"] = {}
    total = sum(s.n_frames for seqs in phases.values() for s in seqs)
    done = 0
    for phase, seqs in phases.items():
        n = sum(s.n_frames for s in seqs)
        V = int(vertex_count)
        with replaced(os.path.join(out_dir, f"{phase}_disp.npy"), "dataset file") as disp_path:
            disp = np.lib.format.open_memmap(disp_path, "w+", np.float32, (n, V, 3))
            arrays = {"pose": np.empty((n, 72), np.float32), "rot": np.empty((n, 216), np.float32),
                      "clo_label": np.zeros((n, len(OUTFITS)), np.float32), "seq": np.empty(n, np.int32),
                      "trans": np.zeros((n, 3), np.float32)}
            i = 0
            for k, s in enumerate(seqs):
                start = i
                for pose, rot, d, *tr in s.chunks():
                    t = len(pose)
                    if i + t > start + s.n_frames:
                        raise RuntimeError(f"{s.name}: more frames than the {s.n_frames} announced")
                    disp[i:i + t] = d
                    arrays["pose"][i:i + t] = np.asarray(pose).reshape(t, 72)
                    arrays["rot"][i:i + t] = np.asarray(rot).reshape(t, 216)
                    if tr:
                        arrays["trans"][i:i + t] = np.asarray(tr[0]).reshape(t, 3)
                    i += t
                if i != start + s.n_frames:
                    raise RuntimeError(f"{s.name}: {i - start} frames, {s.n_frames} announced")
                arrays["clo_label"][start:i, s.outfit] = 1.0
                arrays["seq"][start:i] = k
                done += s.n_frames
                if log:
                    log(f"{phase} {k + 1}/{len(seqs)} sequences, {done}/{total} frames: {s.name}")
            disp.flush()
            del disp
        for name, arr in arrays.items():
            with replaced(os.path.join(out_dir, f"{phase}_{name}.npy"), "dataset file") as tmp:
                np.save(tmp, arr)
        meta["phases"][phase] = {"frames": n, "sequences": [s.name for s in seqs], "info": [s.info for s in seqs]}
    with replaced(os.path.join(out_dir, "meta.json"), "dataset meta") as tmp, open(tmp, "w") as fh:
        json.dump(meta, fh, indent=1, sort_keys=True)
    return meta


@dataclass
class PackedData:
    """A phase of a packed dataset, arrays memory-mapped (displacements can be large)."""

    disp: np.ndarray
    pose: np.ndarray
    rot: np.ndarray
    clo_label: np.ndarray
    seq: np.ndarray
    trans: np.ndarray  # (N, 3) metres, body frame (zeros where the dataset has none)
    meta: dict

    def __len__(self):
        return len(self.pose)


def read_dataset(folder: str, phase: str) -> PackedData:
    """Open one phase of a packed dataset; raises ValueError naming what is missing or wrong."""
    arrays = {}
    for name in ARRAYS:
        p = os.path.join(folder, f"{phase}_{name}.npy")
        if not os.path.isfile(p):
            if name in OPTIONAL:
                continue
            raise ValueError(f"{folder}: missing {phase}_{name}.npy")
        arrays[name] = np.load(p, mmap_mode="r" if name == "disp" else None)
    n = len(arrays["pose"])
    if "seq" not in arrays:
        arrays["seq"] = np.zeros(n, np.int32)
    if "trans" not in arrays:
        arrays["trans"] = np.zeros((n, 3), np.float32)
    for name, a in arrays.items():
        if len(a) != n:
            raise ValueError(f"{folder}: {phase}_{name}.npy has {len(a)} rows, {phase}_pose.npy {n}")
    if arrays["pose"].shape[1:] != (72,) or arrays["rot"].shape[1:] != (216,) or arrays["disp"].shape[2:] != (3,) \
            or arrays["trans"].shape[1:] != (3,):
        raise ValueError(f"{folder}: {phase} arrays have unexpected shapes")
    meta = {}
    mp = os.path.join(folder, "meta.json")
    if os.path.isfile(mp):
        with open(mp) as fh:
            meta = json.load(fh)
    return PackedData(meta=meta, **arrays)


def coverage(disp, labels: np.ndarray, n_outfits: int = len(OUTFITS), threshold: float = 1e-4, frequency: float = 0.0,
             chunk: int = 256) -> np.ndarray:
    """(n_outfits, V) bool: per outfit type, the vertices its frames move by more than
    ``threshold`` metres, in more than ``frequency`` of those frames (0: in any frame).

    Args:
        disp: (N, V, 3) displacements (a memory map is read ``chunk`` frames at a time).
        labels: (N,) outfit index of each frame.
    """
    labels = np.asarray(labels)
    counts = np.zeros((n_outfits, disp.shape[1]))
    for s in range(0, len(labels), chunk):
        moved = np.abs(np.asarray(disp[s:s + chunk])).max(-1) > threshold
        lab = labels[s:s + chunk]
        for k in np.unique(lab):
            counts[k] += moved[lab == k].sum(0)
    frames = np.bincount(labels, minlength=n_outfits)[:, None]
    return counts > frequency * np.maximum(frames, 1) if frequency > 0 else counts > 0


def recorded_clothing(folder: str, n_vertices: int) -> np.ndarray | None:
    """(V,) bool: the clothing vertices the dataset names (``meta.json["clothing_vertices"]``,
    e.g. written by the CAPE reader from the user's official index file), or None when it names
    none (then they are derived from the data with :func:`coverage`)."""
    mp = os.path.join(folder, "meta.json")
    if not os.path.isfile(mp):
        return None
    with open(mp) as fh:
        rec = json.load(fh).get("clothing_vertices")
    if not rec:
        return None
    mask = np.zeros(int(n_vertices), bool)
    mask[np.load(os.path.join(folder, rec["file"]), allow_pickle=False)] = True
    return mask
