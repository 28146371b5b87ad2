"""Train CAPE (``make train``): the VAE-GAN of the paper with the schedule of a config file.

    python -m capenet.train --config configs/default.toml --data data/synthetic --run runs/default
    torchrun --standalone --nproc_per_node 4 -m capenet.train --config ... --data ... --run-dir runs/default
                                     (several processes, DistributedDataParallel: NCCL on GPUs, gloo on the CPU)

Under torchrun the run folder is given as ``--run-dir`` (torchrun's own parser takes ``--run`` for an
abbreviation of its ``--run-path`` and refuses it). ``optim.batch_size`` is the global batch of one
optimiser step: N processes take batch_size / N frames each (contiguous parts of the same sorted
batch, with the same random draws), so N processes train the same network as one (to float rounding).
Validation, checkpoints and ``metrics.jsonl`` are rank 0's; every rank resumes from ``last.pt``.

Checkpoints (``last.pt`` every epoch and every ``--ckpt-every`` steps, ``best.pt`` by validation
error) let a run resume where it stopped (``--resume``, or ``--max-hours`` to stop cleanly).
Everything is seeded. Writes ``metrics.jsonl`` and ``loss.png`` in the run folder.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time

import numpy as np
import torch
import torch.distributed as dist

from cape_addon.core.atomic import replaced
from cape_addon.core.body import Body, pose_features

from .checkpoint import load_state, save_checkpoint
from .config import Config, load_config
from .data.layout import coverage, read_dataset, recorded_clothing
from .losses import mesh_edges
from .training import train_step
from .nn.model import CAPE, MeshAutoencoder, displacement_stats, fc_kernels, set_normalization

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- data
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


# ---------------------------------------------------------------- distributed
def train_device(device_arg: str = "") -> torch.device:
    """``--device``, else this process's GPU (``cuda:LOCAL_RANK`` under torchrun) or the CPU."""
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if not device_arg:
        return torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device_arg)
    if dev.type == "cuda" and dev.index is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        dev = torch.device(f"cuda:{local}")
    return dev


def dist_setup(device: torch.device) -> tuple[int, int]:
    """(rank, world size): under torchrun (WORLD_SIZE > 1) joins the process group, NCCL where
    this process trains on a GPU, gloo on the CPU; (0, 1) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    return rank, world


class _Gen(torch.nn.Module):
    """Encoder + decoder as one module (what DistributedDataParallel wraps for the G step).

    With ``world`` > 1 processes each holding the ``rank``-th part of the global batch, the
    reparameterisation noise is drawn for the whole global batch (every rank's generator is
    seeded alike) and this rank's rows kept: the same noise per example as one process draws."""

    def __init__(self, cape, rank: int = 0, world: int = 1):
        super().__init__()
        self.encoder, self.decoder = cape.encoder, cape.decoder
        self.rank, self.world = rank, world

    def forward(self, x, pose, outfit):
        mu, logvar = self.encoder(x)
        if self.world == 1:
            eps = torch.randn_like(mu)
        else:
            b = mu.shape[0]
            eps = torch.randn((self.world * b,) + tuple(mu.shape[1:]), dtype=mu.dtype, device=mu.device)
            eps = eps[self.rank * b:(self.rank + 1) * b]
        z = mu + eps * torch.exp(0.5 * logvar)
        return self.decoder(z, pose, outfit), mu, logvar


def _over_ranks(r, parts: dict, flag: bool) -> tuple[dict, bool]:
    """The step's logged losses averaged over the ranks (the global batch's: each rank's are
    means over equal parts) and whether ``flag`` is set on any rank (one all-reduce)."""
    keys = list(parts)
    t = torch.tensor([parts[k] for k in keys] + [float(flag)], dtype=torch.float64, device=r.device)
    dist.all_reduce(t)
    vals = t.tolist()
    return {k: v / r.world for k, v in zip(keys, vals)}, vals[-1] > 0


# ---------------------------------------------------------------- helpers
class Progress:
    def __init__(self, total, every=10, quiet=False, start=0):
        """``start``: the step this epoch resumes at (the rate counts only steps run here)."""
        self.total, self.every, self.quiet, self.start = total, every, quiet, start
        self.tty = sys.stdout.isatty()
        self.t0 = time.time()

    def show(self, i, text):
        if self.quiet or (not self.tty and i % self.every and i != self.total):
            return
        el = time.time() - self.t0
        rate = el / max(i - self.start, 1)
        eta = rate * (self.total - i)
        bar = "#" * int(20 * i / max(self.total, 1))
        line = f"[{bar:<20}] {i}/{self.total} {text} | {rate:.2f} s/step, eta {eta / 60:.0f} min"
        print(("\r" + line) if self.tty else line, end="" if self.tty and i < self.total else "\n", flush=True)


#: validations redraw ``loss.png`` at most this often (seconds); the end of a run always draws it
PLOT_EVERY_S = 60.0


def plot_curves(run_dir: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(l) for l in open(os.path.join(run_dir, "metrics.jsonl"))]
    tr = [r for r in rows if r["kind"] == "train"]
    va = [r for r in rows if r["kind"] == "val"]
    if not tr:
        return
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    x = [r["epoch"] for r in tr]
    for k in ("recon", "edge"):
        ax[0].plot(x, [r[k] * 1000 for r in tr], label=f"{k} (mm)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("epoch")
    ax[0].legend()
    ax[0].set_title("generator reconstruction losses")
    ax[1].plot(x, [r["kl"] for r in tr], label="KL")
    if "gan_g" in tr[0]:
        ax[1].plot(x, [r["gan_g"] for r in tr], label="GAN (G)")
        ax[1].plot(x, [r["gan_d"] for r in tr], label="GAN (D)")
    if "adv_c" in tr[0]:
        ax[1].plot(x, [r["adv_c"] for r in tr], label="outfit from z (classifier CE)")
        ax[1].axhline(np.log(4), color="grey", lw=0.5)
    ax[1].set_xlabel("epoch")
    ax[1].legend()
    ax[1].set_title("KL and adversarial losses")
    if va:
        ax[2].plot([r["epoch"] for r in va], [r["ae_mean_mm"] for r in va], "o-", label="val per-vertex error, all (mm)")
        if "ae_clothing_mm" in va[0]:
            ax[2].plot([r["epoch"] for r in va], [r["ae_clothing_mm"] for r in va], "o-", label="val, clothing vertices (mm)")
        ax[2].set_xlabel("epoch")
        ax[2].legend()
        ax[2].set_title("validation auto-encoding error")
    fig.tight_layout()
    fig.savefig(os.path.join(run_dir, "loss.png"), dpi=90)
    plt.close(fig)


@torch.no_grad()
def validate(model, split: Split, device, clothing: np.ndarray | None = None, n_max=512, batch=32) -> dict:
    """Auto-encoding error (mm, per vertex, encoder mean) on up to ``n_max`` frames of ``split``:
    over all vertices, and over the ``clothing`` vertices (V,) bool when given (what selects
    ``best.pt``)."""
    model.eval()
    idx = np.linspace(0, len(split) - 1, min(n_max, len(split))).astype(int)
    dtype = next(model.parameters()).dtype
    errs = []
    for s in range(0, len(idx), batch):
        x, pose, outfit = (t.to(dtype) for t in split.batch(idx[s:s + batch], device))
        mu, _ = model.encoder(x)
        rec = model.decoder(mu, pose, outfit)
        errs.append((rec - x).norm(dim=-1).cpu().numpy())
    e = np.concatenate(errs) * 1000
    model.train()
    out = {"ae_mean_mm": float(e.mean()), "ae_median_mm": float(np.median(e)), "frames": int(len(idx))}
    if clothing is not None and clothing.any():
        out["ae_clothing_mm"] = float(e[:, clothing].mean())
    return out


def make_optimizers(model, cfg: Config):
    """SGD (the paper) or Adam for the generator and, for CAPE, the discriminator at
    ``d_lr_scale`` × the generator's rate and the latent outfit classifier at the generator's
    rate. Returns (opt_g, opt_d or None, opt_c or None)."""
    o = cfg.optim
    disc = getattr(model, "discriminator", None)
    clf = getattr(model, "latent_classifier", None)
    gen = [p for n, p in model.named_parameters() if not n.startswith(("discriminator.", "latent_classifier."))]
    if o.optimizer == "sgd":
        make = lambda params, lr: torch.optim.SGD(params, lr=lr, momentum=o.momentum, weight_decay=o.weight_decay)  # noqa: E731
    elif o.optimizer == "adam":
        make = lambda params, lr: torch.optim.Adam(params, lr=lr, weight_decay=o.weight_decay)  # noqa: E731
    else:
        raise SystemExit(f"unknown optimizer {o.optimizer!r} (sgd or adam)")
    return (make(gen, o.lr), make(disc.parameters(), o.lr * o.d_lr_scale) if disc is not None else None,
            make(clf.parameters(), o.lr) if clf is not None else None)


# ---------------------------------------------------------------- training
class Run:
    """Everything one training run holds: configuration, data, model, optimisers, progress."""

    def __init__(self, args):
        self.args = args
        self.device = train_device(args.device)
        self.rank, self.world = dist_setup(self.device)
        self.cfg = cfg = load_config(args.config)
        if args.epochs:
            cfg.optim.epochs = args.epochs
        if cfg.optim.batch_size % self.world:
            raise SystemExit(f"optim.batch_size {cfg.optim.batch_size} (the global batch) does not split evenly "
                             f"over {self.world} processes")
        self.batch = cfg.optim.batch_size // self.world  # this process's part of each batch
        self.state = {"epoch": 0, "step": 0, "global_step": 0, "best": math.inf, "train_seconds": 0.0, "stale": 0}
        self.t_start = self.t_plot = time.time()  # t_plot: when loss.png was last drawn
        self.last_path = os.path.join(args.run, "last.pt")
        self.metrics_path = os.path.join(args.run, "metrics.jsonl")
        self.tb = None  # capenet.tblog.TensorBoard with --tensorboard, on rank 0


def setup(args) -> Run:
    """Data, mesh hierarchy, model (with its output mask from the training split), optimisers."""
    r = Run(args)
    cfg, o = r.cfg, r.cfg.optim
    if r.device.type == "cpu" and args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(o.seed)  # alike on every rank: each draws the global batch's noise (_Gen)
    np.random.seed(o.seed)
    r.body = dataset_body(args.data)
    r.train_split, r.val_split, r.val_rule = training_splits(args.data)
    spec = cfg.network.motion_spec()
    if spec is not None:  # validation with the full dynamics
        r.train_split.add_motion(spec, cfg.optim.static_share)
        r.val_split.add_motion(spec)
    if r.train_split.disp.shape[1] != r.body.n_vertices:
        raise SystemExit(f"{args.data}: displacements have {r.train_split.disp.shape[1]} vertices, body.npz {r.body.n_vertices}")
    from .mesh import HIERARCHY_CACHE, cached_hierarchy

    hier = cached_hierarchy(r.body.vertices, r.body.faces, HIERARCHY_CACHE)
    if args.model == "coma":  # the unconditioned baseline: reconstruction and edge losses only
        r.model = MeshAutoencoder(hier, cfg.network).to(r.device)
        cfg.loss.kl, cfg.loss.gan, cfg.loss.adv = 0.0, 0.0, 0.0  # (the inside penalty applies to both)
    else:
        r.model = CAPE(hier, cfg.network).to(r.device)
    if cfg.optim.init_weights:
        init_from_weights(r.model, os.path.join(ROOT, cfg.optim.init_weights))
    cover = r.train_split.coverage()
    named = recorded_clothing(args.data, cover.shape[1])
    # the clothing vertices validation measures: the set the dataset names (the official CAPE
    # one), else every vertex a training garment covers
    r.clothing = cover.any(0) if named is None else named
    dec = r.model.decoder
    if dec.masked:
        mode = cfg.network.output_mask
        where = r.clothing if mode == "clothing" else cover.any(0)
        mask = cover if (mode == "outfit" and dec.conditioned) else np.repeat(where[None], len(dec.out_mask), 0)
        dec.out_mask.copy_(torch.from_numpy(mask.astype(np.float32)))
    r.loss_scale = cfg.loss.length_scale  # metres → the loss unit: a number, or 1 / std (V, 3)
    if cfg.network.normalize == "vertex" or cfg.loss.unit == "std":
        mean, std = displacement_stats(r.train_split.disp)  # the training frames only
        if cfg.network.normalize == "vertex":
            set_normalization(r.model, mean, std)
        if cfg.loss.unit == "std":
            r.loss_scale = torch.from_numpy(1.0 / std).to(r.device)
    r.edges = torch.as_tensor(mesh_edges(r.body.faces), device=r.device)
    r.normals = torch.as_tensor(r.body.normals, device=r.device)
    r.dtype = getattr(torch, getattr(args, "dtype", "float32"))
    if r.dtype != torch.float32:  # --dtype float64: (near) exact arithmetic, for comparing runs
        r.model.to(r.dtype)
        r.normals = r.normals.to(r.dtype)
        if isinstance(r.loss_scale, torch.Tensor):
            r.loss_scale = r.loss_scale.to(r.dtype)
    r.opt_g, r.opt_d, r.opt_c = make_optimizers(r.model, cfg)
    os.makedirs(args.run, exist_ok=True)
    return r


def init_from_weights(model, path: str) -> list[str]:
    """Load the parameters of a weights file (:func:`capenet.checkpoint.save_weights`) whose name
    and shape match ``model``'s (a motion model started from the shipped pose-only one: its new
    dynamic head keeps its initialisation; buffers such as the output mask come from the data).
    Returns the names loaded; SystemExit when nothing matches."""
    from cape_addon.core.npzio import load_npz

    try:
        d = load_npz(path)
    except Exception as exc:
        raise SystemExit(f"optim.init_weights: {path} is not a readable weights file ({exc})") from None
    own = dict(model.named_parameters())
    got = [k[len("param/"):] for k in d if k.startswith("param/")]
    loaded = [k for k in got if k in own and tuple(own[k].shape) == tuple(d["param/" + k].shape)]
    if not loaded:
        raise SystemExit(f"optim.init_weights: no parameter of {path} fits this network")
    with torch.no_grad():
        for k in loaded:
            own[k].copy_(torch.from_numpy(d["param/" + k]))
    print(f"initialised {len(loaded)} of {len(own)} parameter tensors from {path}", flush=True)
    return loaded


def resume(r: Run) -> None:
    """Continue from ``last.pt`` (weights, optimisers, progress, RNG) with ``--resume``; refuse to
    overwrite an existing run without ``--resume`` or ``--force``."""
    a = r.args
    if a.resume and os.path.isfile(r.last_path):
        st = load_state(r.last_path)
        r.model.load_state_dict(st["model"])
        for opt, key in ((r.opt_g, "opt_g"), (r.opt_d, "opt_d"), (r.opt_c, "opt_c")):
            if opt is not None and st.get(key) is not None:
                opt.load_state_dict(st[key])
        r.state.update(st["progress"])
        torch.set_rng_state(st["rng"])
        if st.get("rng_cuda") is not None and r.device.type == "cuda":
            torch.cuda.set_rng_state(st["rng_cuda"], r.device)
        if r.rank == 0:
            drop_metrics_after(r.metrics_path, r.state["global_step"])
        if r.rank == 0:
            print(f"resumed {r.last_path}: epoch {r.state['epoch']}, step {r.state['step']}", flush=True)
    elif os.path.isfile(r.last_path) and not a.force:
        raise SystemExit(f"{r.last_path} exists: pass --resume to continue that run or --force to start over")


def drop_metrics_after(path: str, global_step: int) -> None:
    """Forget the ``metrics.jsonl`` rows a killed run wrote after its last checkpoint
    (from the first training row past ``global_step`` on), so a resumed run's curves and
    validations are logged once."""
    if not os.path.isfile(path):
        return
    keep = []
    with open(path) as fh:
        for line in fh:
            row = json.loads(line)
            if row.get("kind") == "train" and row.get("step", 0) > global_step:
                break
            keep.append(line)
    with replaced(path) as tmp, open(tmp, "w") as fh:
        fh.writelines(keep)


def checkpoint(r: Run, path: str, val: dict | None = None) -> None:
    if r.rank != 0:
        return
    a, B = r.args, r.cfg.optim.batch_size
    meta_data = {k: r.train_split.meta.get(k) for k in ("source", "seed", "generator_version", "vertex_count", "topology_hash")}
    hours = round((r.state["train_seconds"] + time.time() - r.t_start) / 3600, 3)
    st = {"model": r.model.state_dict(), "opt_g": r.opt_g.state_dict(), "opt_d": r.opt_d.state_dict() if r.opt_d else None,
          "opt_c": r.opt_c.state_dict() if r.opt_c else None, "model_kind": a.model,
          "progress": dict(r.state, train_seconds=r.state["train_seconds"] + time.time() - r.t_start),
          "rng": torch.get_rng_state(), "config": r.cfg.raw, "config_path": a.config,
          **({"rng_cuda": torch.cuda.get_rng_state(r.device)} if r.device.type == "cuda" else {}),
          "meta": {"provenance": {
              "data": {"path": os.path.relpath(os.path.abspath(a.data), ROOT), **meta_data,
                       "train_frames": len(r.train_split), "val_frames": len(r.val_split), "validation": r.val_rule,
                       "clothing_vertices": int(r.clothing.sum())},
              "training": {"config": os.path.relpath(os.path.abspath(a.config), ROOT), "epochs_done": r.state["epoch"],
                           "steps": r.state["global_step"], "batch_size": B, "world_size": r.world,
                           "device": str(r.device) if r.device.type == "cpu" else torch.cuda.get_device_name(r.device),
                           "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
                           "hours": hours, "finished": datetime.datetime.now().isoformat(timespec="seconds")}},
              "metrics": {"val": val} if val else {}}}
    save_checkpoint(path, st)


def validate_and_checkpoint(r: Run, steps_per_epoch: int) -> None:
    """Validate (rank 0), keep ``best.pt`` by the clothing-vertex error, count validations without
    improvement (``optim.patience``), write ``last.pt`` and the curves; every rank takes rank 0's
    count (so all stop early together)."""
    if r.rank == 0:
        _validate_and_checkpoint(r, steps_per_epoch)
    if r.world > 1:
        t = torch.tensor([r.state["best"], r.state.get("stale", 0)], dtype=torch.float64, device=r.device)
        dist.broadcast(t, 0)
        r.state["best"], r.state["stale"] = t[0].item(), int(t[1].item())


def validation_picture(r: Run, n: int = 3) -> np.ndarray:
    """(H, W, 3) uint8: a few validation frames as the data has them and as auto-encoded now."""
    from .tblog import decoded_frames_picture

    idx = np.linspace(0, len(r.val_split) - 1, n).astype(int)
    r.model.eval()
    with torch.no_grad():
        x, pose, outfit = (t.to(r.dtype) for t in r.val_split.batch(idx, r.device))
        mu, _ = r.model.encoder(x)
        rec = r.model.decoder(mu, pose, outfit)
    r.model.train()
    up = int(np.argmax(np.abs(r.body.smpl_to_body @ np.array([0.0, 1.0, 0.0]))))
    side = int(np.argmax(np.abs(r.body.smpl_to_body @ np.array([1.0, 0.0, 0.0]))))
    return decoded_frames_picture(r.body.vertices, x.cpu().numpy(), rec.cpu().numpy(), up, side)


def _validate_and_checkpoint(r: Run, steps_per_epoch: int) -> None:
    val = validate(r.model, r.val_split, r.device, r.clothing)
    at = r.state["epoch"] + r.state["step"] / steps_per_epoch
    with open(r.metrics_path, "a") as fh:
        fh.write(json.dumps({"kind": "val", "epoch": at, **val}) + "\n")
    key = val.get("ae_clothing_mm", val["ae_mean_mm"])
    if r.tb is not None:
        r.tb.scalars("val", val, r.state["global_step"])
        r.tb.image("val/decoded_frames", validation_picture(r), r.state["global_step"])
    print(f"epoch {at:.2f}: val per-vertex error {key:.2f} mm on clothing vertices ({val['ae_mean_mm']:.2f} on all)", flush=True)
    if key < r.state["best"]:
        r.state["best"], r.state["stale"] = key, 0
        checkpoint(r, os.path.join(r.args.run, "best.pt"), val)
    else:
        r.state["stale"] = r.state.get("stale", 0) + 1
    checkpoint(r, r.last_path, val)
    if time.time() - r.t_plot >= PLOT_EVERY_S:  # a long run's curves follow it; the run's end plots anyway
        plot_curves(r.args.run)
        r.t_plot = time.time()


def train_epoch(r: Run, gen_ddp, disc_ddp, clf_ddp, steps_per_epoch: int, deadline) -> bool:
    """The rest of the current epoch (from ``state['step']``). Returns True where a time or step
    limit stopped it."""
    a, o, st = r.args, r.cfg.optim, r.state
    B, epoch = o.batch_size, st["epoch"]  # the global batch; this rank trains on its part of each
    perm = np.random.default_rng(o.seed * 1000 + epoch).permutation(len(r.train_split))
    perm = perm[:steps_per_epoch * B]
    perm_d = None
    if o.d_real_batch == "own" and getattr(r.model, "discriminator", None) is not None and r.cfg.loss.gan > 0:
        perm_d = np.random.default_rng([o.seed, 1, epoch]).permutation(len(r.train_split))[:steps_per_epoch * B]
    prog = Progress(steps_per_epoch, every=a.log_every, quiet=r.rank != 0, start=st["step"])
    acc, nacc = {}, 0
    disc = getattr(r.model, "discriminator", None)
    clf = getattr(r.model, "latent_classifier", None)
    if r.rank == 0:
        print(f"epoch {epoch + 1}/{o.epochs} lr {o.lr_at(epoch):.2e}", flush=True)
    for step in range(st["step"], steps_per_epoch):
        lr = o.lr_at(epoch + step / steps_per_epoch)
        for opt, scale in ((r.opt_g, 1.0), (r.opt_d, o.d_lr_scale), (r.opt_c, 1.0)):
            for g in (opt.param_groups if opt else []):
                g["lr"] = lr * scale
        other = None
        if o.encode_other_frame > 0 and a.model == "cape":
            # drawn for the global batch alike on every rank (the 0 was once the rank)
            other = (o.encode_other_frame, np.random.default_rng([o.seed, 0, epoch, step]))
        batch = r.train_split.batch(perm[step * B:(step + 1) * B], r.device, other, share=(r.rank, r.world))
        real = None
        if perm_d is not None:  # the discriminator's real examples, drawn on their own
            real = r.train_split.batch(perm_d[step * B:(step + 1) * B], r.device, share=(r.rank, r.world))
        if r.dtype != torch.float32:
            batch = tuple(t.to(r.dtype) for t in batch)
            real = tuple(t.to(r.dtype) for t in real) if real is not None else None
        try:
            parts = train_step(gen_ddp, disc, batch, r.opt_g, r.opt_d, r.edges, r.cfg.loss, disc_train=disc_ddp,
                               grad_clip=o.grad_clip, clf=clf, clf_train=clf_ddp, opt_c=r.opt_c, normals=r.normals,
                               scale=r.loss_scale, real=real, fc_l2=o.fc_l2, fc=fc_kernels(r.model) if o.fc_l2 else None)
        except FloatingPointError as exc:
            raise SystemExit(f"epoch {epoch + 1} step {step}: {exc}") from None
        time_up = None
        if r.world > 1:  # the global batch's losses, and a time limit every rank stops at together
            parts, time_up = _over_ranks(r, parts, bool(deadline and time.time() > deadline))
        for k, v in parts.items():
            acc[k] = acc.get(k, 0.0) + v
        nacc += 1
        st["step"] = step + 1
        st["global_step"] += 1
        prog.show(step + 1, f"rec {parts['recon'] * 1000:.2f} mm edge {parts['edge'] * 1000:.2f} mm kl {parts['kl']:.1f}"
                  + (f" G {parts['gan_g']:.2f} D {parts['gan_d']:.2f}" if "gan_g" in parts else "")
                  + (f" adv {parts['adv_c']:.2f}" if "adv_c" in parts else ""))
        if r.rank == 0 and (st["global_step"] % a.log_every == 0):
            mean = {k: v / nacc for k, v in acc.items()}
            with open(r.metrics_path, "a") as fh:
                fh.write(json.dumps({"kind": "train", "epoch": epoch + (step + 1) / steps_per_epoch,
                                     "step": st["global_step"], "lr": lr, **mean}) + "\n")
            if r.tb is not None:
                r.tb.scalars("train", {**mean, "lr": lr, "epoch": epoch + (step + 1) / steps_per_epoch}, st["global_step"])
            acc, nacc = {}, 0
        if r.rank == 0 and a.ckpt_every and st["global_step"] % a.ckpt_every == 0:
            checkpoint(r, r.last_path)
        if time_up is None:
            time_up = bool(deadline and time.time() > deadline)
        if time_up or (a.max_steps and st["global_step"] >= a.max_steps):
            return True
    return False


def train(args) -> dict:
    """``make train``: :func:`setup`, :func:`resume`, then epochs of :func:`train_epoch`, each
    ending in :func:`validate_and_checkpoint`, until the config's epochs, a limit or
    ``optim.patience`` validations without improvement."""
    r = setup(args)
    resume(r)
    if getattr(args, "tensorboard", "") and r.rank == 0:
        from .tblog import TensorBoard

        r.tb = TensorBoard(args.tensorboard, r.state["global_step"])
    o = r.cfg.optim
    gen = _Gen(r.model, r.rank, r.world) if args.model == "cape" else r.model
    disc = getattr(r.model, "discriminator", None)
    clf = getattr(r.model, "latent_classifier", None)
    gen_ddp, disc_ddp, clf_ddp = gen, disc, clf
    if r.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # every rank holds the same weights (same seed, or the same last.pt), DDP broadcasts rank
        # 0's anyway; the gradients of all three networks are averaged over the ranks, which with
        # equal parts and mean losses is the gradient of the global batch. The baseline's encoder
        # leaves fc_logvar unused (find_unused_parameters keeps its gradient None, as without DDP).
        # The buffers (mesh graph, output mask) are alike everywhere: not re-sent every forward.
        import inspect

        kw = {"device_ids": [r.device.index] if r.device.type == "cuda" else None}
        kw["forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(DDP).parameters else "broadcast_buffers"] = False
        gen_ddp = DDP(gen, find_unused_parameters=args.model == "coma", **kw)
        disc_ddp = DDP(disc, **kw) if disc is not None else None
        clf_ddp = DDP(clf, **kw) if clf is not None else None
    steps_per_epoch = len(r.train_split) // o.batch_size
    if r.rank == 0:
        print(f"train {len(r.train_split)} frames, validation {len(r.val_split)} ({r.val_rule}), "
              f"{int(r.clothing.sum())} clothing vertices", flush=True)
        if r.world > 1:
            print(f"{r.world} processes ({r.device.type}, {dist.get_backend()}): batch {o.batch_size} = "
                  f"{r.world} × {r.batch}", flush=True)
    deadline = r.t_start + args.max_hours * 3600 if args.max_hours else None
    st = r.state
    stop = False
    r.model.train()
    while st["epoch"] < o.epochs and not stop:
        stop = train_epoch(r, gen_ddp, disc_ddp, clf_ddp, steps_per_epoch, deadline)
        end_of_epoch = st["step"] >= steps_per_epoch
        if end_of_epoch:
            st["epoch"] += 1
            st["step"] = 0
        if end_of_epoch or (stop and st["step"] > 0):
            # validate at every epoch end, and where a time or step limit stops the run mid-epoch
            # (so best.pt never misses the last hours of a stopped run)
            validate_and_checkpoint(r, steps_per_epoch)
            if o.patience and st.get("stale", 0) >= o.patience:
                if r.rank == 0:
                    print(f"early stop: {o.patience} validations without improvement", flush=True)
                stop = True
        else:
            checkpoint(r, r.last_path)
    if r.tb is not None:
        r.tb.close()
    if r.rank == 0:
        plot_curves(args.run)
        print(f"stopped at epoch {st['epoch']} step {st['step']} ({'done' if st['epoch'] >= o.epochs else 'resume with --resume'})")
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
    return st


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="train CAPE")
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "default.toml"))
    ap.add_argument("--data", required=True, help="packed dataset folder (make data, or python -m capenet.data.cape)")
    ap.add_argument("--run", "--run-dir", dest="run", required=True,
                    help="run folder (checkpoints, metrics, plots); --run-dir under torchrun")
    ap.add_argument("--model", choices=["cape", "coma"], default="cape",
                    help="cape: the VAE-GAN; coma: the unconditioned mesh-autoencoder baseline")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true", help="start over even if the run folder has a checkpoint")
    ap.add_argument("--epochs", type=int, default=0, help="override the config's epochs")
    ap.add_argument("--max-steps", type=int, default=0)
    ap.add_argument("--max-hours", type=float, default=0.0, help="stop cleanly (checkpoint) after this long")
    ap.add_argument("--device", default="")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                    help="float64: train in double precision (slow; for comparing runs, e.g. 2 processes with 1, "
                         "where float32 rounding alone moves this network's gradients by ~1%%)")
    ap.add_argument("--smpl-model", default="", help="with a CAPE release as --data: your licensed SMPL model file")
    ap.add_argument("--faces", default="", help="with a CAPE release as --data: the triangle list (.obj/.ply/.npy)")
    ap.add_argument("--cape-out", default=os.path.join(ROOT, "data", "cape"), help="where a CAPE release is converted to")
    ap.add_argument("--tensorboard", default="", metavar="DIR",
                    help="also write the losses, validation errors, learning rate and decoded frames as TensorBoard events here")
    ap.add_argument("--log-every", type=int, default=20)
    ap.add_argument("--ckpt-every", type=int, default=200)
    a = ap.parse_args(argv)
    a.data = prepare_data(a.data, a.smpl_model, a.faces, a.cape_out)
    train(a)
    return 0


def is_packed(folder: str) -> bool:
    return all(os.path.isfile(os.path.join(folder, f)) for f in ("train_disp.npy", "train_rot.npy", "body.npz"))


def prepare_data(folder: str, smpl_model: str = "", faces: str = "", out_root: str = "") -> str:
    """A packed project dataset as is; a CAPE release (raw or packed) converted once into
    ``data/cape/<name>`` with the user's own SMPL model and triangle list."""
    if is_packed(folder):
        return folder
    if not os.path.isdir(folder):
        raise SystemExit(f"--data {folder}: no such folder (run `make data` for the synthetic set)")
    from .data.cape.common import CapeDataError
    from .data.cape.convert import convert

    if not smpl_model:
        raise SystemExit(f"{folder} is not a packed dataset; if it is a CAPE release, also give --smpl-model "
                         "(make train DATA=... SMPL_MODEL=...) so the reader can build the SMPL-topology body")
    out = os.path.join(out_root or os.path.join(ROOT, "data", "cape"), os.path.basename(os.path.normpath(folder)))
    try:
        convert(folder, out, smpl_model=smpl_model, faces=faces or None, log=print)
    except CapeDataError as exc:
        raise SystemExit(f"cape: {exc}") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
