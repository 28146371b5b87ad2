"""The training data of ``make train``: a packed dataset's phases as batches (:class:`Split`),
the training and validation splits (:func:`training_splits`), the body the displacements belong
to, and a CAPE release converted once into the packed layout (:func:`prepare_data`).
"""
from __future__ import annotations

import os

import numpy as np
import torch

from cape_addon.core.body import Body, pose_features

from .layout import coverage, read_dataset

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: where a dataset has no validation phase, its last this many training frames are held out for
#: validation (the official CAPE code's rule) and not trained on
VAL_FALLBACK_FRAMES = 100


class Split:
    """One phase of a packed dataset (or the frames ``rows`` of it) as batches of
    (disp (B,V,3) metres, pose (B,126), outfit (B,4) one-hot)."""

    def __init__(self, folder: str, phase: str, rows: np.ndarray | None = None):
        d = read_dataset(folder, phase)
        rows = np.arange(len(d.pose)) if rows is None else np.asarray(rows)
        self.phase, self.rows = phase, rows
        self.disp = d.disp if len(rows) == len(d.pose) else _Rows(d.disp, rows)  # memory-mapped
        rot = np.asarray(d.rot, np.float32)[rows]
        self.pose = pose_features(rot.reshape(len(rot), 24, 3, 3))  # the runtime's own condition
        self.outfit = np.asarray(d.clo_label, np.float32)[rows]
        self.seq = np.asarray(d.seq)[rows]
        self.meta = d.meta
        self._rot, self._trans = rot, np.asarray(d.trans, np.float64)[rows]
        # frames grouped by sequence: for each frame its sorted position, its sequence's first
        # sorted position and frame count (what same_sequence draws from)
        order = np.argsort(self.seq, kind="stable")
        _, start, count = np.unique(self.seq[order], return_index=True, return_counts=True)
        pos = np.empty(len(order), np.int64)
        pos[order] = np.arange(len(order))
        group = np.repeat(np.arange(len(start)), count)[pos]
        self._order, self._pos, self._first, self._count = order, pos, start[group], count[group]
        self.n_sequences = len(start)  # the sequences these frames come from

    def __len__(self):
        return len(self.pose)

    def add_motion(self, spec, static_share: float = 0.0) -> None:
        """Append each frame's motion window (:func:`cape_addon.core.conditioning.condition_sequence`
        over its sequence, at the dataset's fps) and a dynamics amount to the pose input: the
        decoder input of a motion model. The amount is 0 on a fixed ``static_share`` of the frames
        (spread evenly, the same in every epoch and on every rank), 1 on the others: the pose-only
        part is trained on its own there, so that Dynamics 0 is a pose-only model."""
        from cape_addon.core.conditioning import condition_sequence

        fps = float(self.meta.get("fps", 30.0))
        manifest = {"condition_joints": [], "motion": spec.to_manifest()}
        motion = np.zeros((len(self), spec.size), np.float32)
        for k in np.unique(self.seq):
            rows = np.flatnonzero(self.seq == k)  # in time order (contiguous in the layout)
            R = self._rot[rows].reshape(len(rows), 24, 3, 3)
            motion[rows] = condition_sequence(manifest, R, self._trans[rows], fps)["motion"]
        amount = np.ones((len(self), 1), np.float32)
        if static_share > 0:
            amount[(np.arange(len(self)) * 0.6180339887498949) % 1.0 < static_share] = 0.0
        self.pose = np.concatenate([self.pose, motion, amount], axis=1)

    def batch(self, idx, device, other=None, share=(0, 1)):
        """Frames ``idx`` (sorted) as (disp, pose, outfit); with ``other`` = (p, rng), a fourth
        tensor: for each frame, with probability p another random frame of its sequence
        (:meth:`same_sequence`), else the frame itself: what the encoder sees.

        ``share`` = (rank, world): only this process's part of the batch, the rank-th of
        ``world`` equal contiguous parts of the sorted frames; the random choices are drawn for
        the whole batch first, so the parts together are what one process draws."""
        idx = np.sort(np.asarray(idx))
        if other is not None:
            p, rng = other
            enc = np.where(rng.random(len(idx)) < p, self.same_sequence(idx, rng), idx)
        rank, world = share
        if world > 1:
            if len(idx) % world:
                raise ValueError(f"a batch of {len(idx)} frames does not split into {world} equal parts")
            part = slice(rank * len(idx) // world, (rank + 1) * len(idx) // world)
            idx = idx[part]
            enc = enc[part] if other is not None else None
        out = (torch.from_numpy(np.ascontiguousarray(self.disp[idx], dtype=np.float32)).to(device),
               torch.from_numpy(self.pose[idx]).to(device), torch.from_numpy(self.outfit[idx]).to(device))
        if other is None:
            return out
        x_enc = np.asarray(self.disp[np.sort(enc)], dtype=np.float32)[np.argsort(np.argsort(enc))]
        return out + (torch.from_numpy(np.ascontiguousarray(x_enc)).to(device),)

    def same_sequence(self, idx, rng) -> np.ndarray:
        """For each frame in ``idx``, a uniformly random other frame of the same sequence (the
        frame itself where its sequence has one frame)."""
        idx = np.asarray(idx)
        n, first = self._count[idx], self._first[idx]
        k = rng.integers(0, np.maximum(n - 1, 1))
        k = k + (k >= self._pos[idx] - first)  # skip the frame itself
        return np.where(n > 1, self._order[first + np.minimum(k, n - 1)], idx)

    def coverage(self) -> np.ndarray:
        """(n_outfits, V) bool: the vertices some frame of each outfit type moves (what a garment
        of that type can cover; :func:`capenet.data.layout.coverage`)."""
        return coverage(self.disp, self.outfit.argmax(1), self.outfit.shape[1])


class _Rows:
    """Row subset of a (memory-mapped) array, indexed like the array (``a[idx]``, ``a[s:e]``)."""

    def __init__(self, a, rows):
        self.a, self.rows = a, np.asarray(rows)
        self.shape = (len(self.rows),) + tuple(a.shape[1:])

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, idx):
        r = self.rows[idx]
        if np.ndim(r) == 0:
            return self.a[int(r)]
        order = np.argsort(r)
        got = np.asarray(self.a[r[order]])
        return got[np.argsort(order)]


def training_splits(folder: str) -> tuple[Split, Split, str]:
    """(train, validation, rule): the dataset's ``val`` phase where it has one, else the last
    :data:`VAL_FALLBACK_FRAMES` frames of ``train`` (a fifth of them for a set under 500
    frames), held out and not trained on. The test phase is never touched here: it is
    ``make eval``'s alone."""
    if os.path.isfile(os.path.join(folder, "val_pose.npy")):
        return Split(folder, "train"), Split(folder, "val"), "the dataset's val phase"
    n = len(read_dataset(folder, "train").pose)
    k = min(VAL_FALLBACK_FRAMES, n // 5)
    if k < 1:
        raise SystemExit(f"{folder}: no val phase, and {n} training frames are too few to hold some out for validation")
    return (Split(folder, "train", np.arange(n - k)), Split(folder, "train", np.arange(n - k, n)),
            f"the last {k} training frames (no val phase; the official CAPE code holds out the last {VAL_FALLBACK_FRAMES})")


def dataset_body(folder: str) -> Body:
    p = os.path.join(folder, "body.npz")
    if not os.path.isfile(p):
        raise SystemExit(f"{folder}: no body.npz (the template the displacements belong to)")
    return Body.load(p)


def is_packed(folder: str) -> bool:
    return all(os.path.isfile(os.path.join(folder, f)) for f in ("train_disp.npy", "train_rot.npy", "body.npz"))


def prepare_data(folder: str, smpl_model: str = "", faces: str = "", out_root: str = "") -> str:
    """A packed project dataset as is; a CAPE release (raw or packed) converted once into
    ``data/cape/<name>`` with the user's own SMPL model and triangle list."""
    if is_packed(folder):
        return folder
    if not os.path.isdir(folder):
        raise SystemExit(f"--data {folder}: no such folder (run `make data` for the synthetic set)")
    from .cape.common import CapeDataError
    from .cape.convert import convert

    if not smpl_model:
        raise SystemExit(f"{folder} is not a packed dataset; if it is a CAPE release, also give --smpl-model "
                         "(make train DATA=... SMPL_MODEL=...) so the reader can build the SMPL-topology body")
    out = os.path.join(out_root or os.path.join(ROOT, "data", "cape"), os.path.basename(os.path.normpath(folder)))
    try:
        convert(folder, out, smpl_model=smpl_model, faces=faces or None, log=print)
    except CapeDataError as exc:
        raise SystemExit(f"cape: {exc}") from None
    return out
