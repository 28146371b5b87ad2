"""CAPE's packed training layout, shared by every data source.

A dataset folder holds, per phase (``train``, ``test``):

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
======================  ==============  =====================================================

and ``meta.json``: ``{"source", "vertex_count", "topology_hash", "outfits", "fps", "phases":
{phase: {"frames", "sequences": [names]}}, "body": <body asset file name or null>, ...}``.
The body's rest mesh (template) the displacements are relative to is ``body.npz`` in the folder
(a :class:`cape_addon.core.body.Body` asset) when the source has one body, so that training and
evaluation need nothing else.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

OUTFITS = ("shortlong", "shortshort", "longshort", "longlong")
PHASES = ("train", "test")
ARRAYS = ("disp", "pose", "rot", "clo_label", "seq")


@dataclass
class Sequence:
    """One motion of one outfit instance: T frames."""

    name: str
    pose: np.ndarray  # (T, 72) SMPL axis-angle, radians
    rot: np.ndarray  # (T, 24, 3, 3) local rotations, body frame
    disp: np.ndarray  # (T, V, 3) metres, rest pose, body frame
    outfit: int  # index into OUTFITS
    info: dict = field(default_factory=dict)  # style parameters, motion name, ...


def write_dataset(out_dir: str, phases: dict[str, list[Sequence]], meta: dict) -> dict:
    """Write sequences in the packed layout; returns the full meta written to ``meta.json``."""
    os.makedirs(out_dir, exist_ok=True)
    meta = dict(meta)
    meta["phases"] = {}
    for phase, seqs in phases.items():
        n = sum(len(s.pose) for s in seqs)
        V = seqs[0].disp.shape[1] if seqs else 0
        arrays = {
            "disp": np.lib.format.open_memmap(os.path.join(out_dir, f"{phase}_disp.npy"), "w+", np.float32, (n, V, 3)),
            "pose": np.empty((n, 72), np.float32), "rot": np.empty((n, 216), np.float32),
            "clo_label": np.zeros((n, len(OUTFITS)), np.float32), "seq": np.empty(n, np.int32),
        }
        i = 0
        for k, s in enumerate(seqs):
            T = len(s.pose)
            arrays["disp"][i:i + T] = s.disp
            arrays["pose"][i:i + T] = s.pose
            arrays["rot"][i:i + T] = s.rot.reshape(T, 216)
            arrays["clo_label"][i:i + T, s.outfit] = 1.0
            arrays["seq"][i:i + T] = k
            i += T
        arrays["disp"].flush()
        del arrays["disp"]
        for name, arr in arrays.items():
            np.save(os.path.join(out_dir, f"{phase}_{name}.npy"), arr)
        meta["phases"][phase] = {"frames": n, "sequences": [s.name for s in seqs],
                                 "info": [s.info for s in seqs]}
    with open(os.path.join(out_dir, "meta.json"), "w") as fh:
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
    meta: dict

    def __len__(self):
        return len(self.pose)


def read_dataset(folder: str, phase: str) -> PackedData:
    """Open one phase of a packed dataset; raises ValueError naming what is missing or wrong."""
    arrays = {}
    for name in ARRAYS:
        p = os.path.join(folder, f"{phase}_{name}.npy")
        if not os.path.isfile(p):
            if name == "seq":  # CAPE's own packed files have no sequence ids
                continue
            raise ValueError(f"{folder}: missing {phase}_{name}.npy")
        arrays[name] = np.load(p, mmap_mode="r" if name == "disp" else None)
    n = len(arrays["pose"])
    if "seq" not in arrays:
        arrays["seq"] = np.zeros(n, np.int32)
    for name, a in arrays.items():
        if len(a) != n:
            raise ValueError(f"{folder}: {phase}_{name}.npy has {len(a)} rows, {phase}_pose.npy {n}")
    if arrays["pose"].shape[1:] != (72,) or arrays["rot"].shape[1:] != (216,) or arrays["disp"].shape[2:] != (3,):
        raise ValueError(f"{folder}: {phase} arrays have unexpected shapes")
    meta = {}
    mp = os.path.join(folder, "meta.json")
    if os.path.isfile(mp):
        with open(mp) as fh:
            meta = json.load(fh)
    return PackedData(meta=meta, **arrays)
