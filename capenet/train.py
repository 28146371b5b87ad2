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

Here: the run (:func:`train`: :func:`setup`, :func:`resume`, epochs), one epoch
(:func:`train_epoch`, :func:`end_epoch`) and the checkpoints (:func:`checkpoint`,
:func:`resume`, :func:`validate_and_checkpoint`); the data are :mod:`capenet.data.splits`'s, the
processes :mod:`capenet.distributed`'s, the curves :mod:`capenet.curves`'s.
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

from .checkpoint import load_state, save_checkpoint
from .config import Config, load_config
from .curves import plot_curves
from .data.layout import recorded_clothing
from .data.splits import Split, dataset_body, prepare_data, training_splits
from .distributed import dist_setup, over_ranks, train_device, wrap_networks
from .losses import mesh_edges, uniform_laplacian
from .training import train_step
from .nn.model import CAPE, MeshAutoencoder, displacement_stats, fc_kernels, set_normalization

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


@torch.no_grad()
def validate(model, split: Split, device, clothing: np.ndarray | None = None, n_max=512, batch=32,
             edges: torch.Tensor | None = None) -> dict:
    """Auto-encoding error (mm, per vertex, encoder mean) on up to ``n_max`` frames of ``split``:
    over all vertices, and over the ``clothing`` vertices (V,) bool when given (what selects
    ``best.pt``); with the mesh ``edges`` (E, 2) and ``clothing`` also the folds there (mean norm
    of the uniform Laplacian, mm) of the data and of the reconstructions, as make eval measures
    them."""
    model.eval()
    idx = np.linspace(0, len(split) - 1, min(n_max, len(split))).astype(int)
    dtype = next(model.parameters()).dtype
    errs, folds = [], []
    for s in range(0, len(idx), batch):
        x, pose, outfit = (t.to(dtype) for t in split.batch(idx[s:s + batch], device))
        mu, _ = model.encoder(x)
        rec = model.decoder(mu, pose, outfit)
        errs.append((rec - x).norm(dim=-1).cpu().numpy())
        if edges is not None:
            folds.append([uniform_laplacian(d, edges).norm(dim=-1).cpu().numpy() for d in (x, rec)])
    e = np.concatenate(errs) * 1000
    model.train()
    out = {"ae_mean_mm": float(e.mean()), "ae_median_mm": float(np.median(e)), "frames": int(len(idx))}
    if clothing is not None and clothing.any():
        out["ae_clothing_mm"] = float(e[:, clothing].mean())
        if folds:
            for k, name in enumerate(("folds_data_mm", "folds_reconstruction_mm")):
                out[name] = float(np.concatenate([f[k] for f in folds])[:, clothing].mean() * 1000)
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
        cfg.loss.kl, cfg.loss.gan, cfg.loss.adv, cfg.loss.fold = 0.0, 0.0, 0.0, 0.0  # (the inside penalty applies to both)
    else:
        r.model = CAPE(hier, cfg.network).to(r.device)
    if cfg.optim.init_weights:
        init_from_weights(r.model, os.path.join(ROOT, cfg.optim.init_weights), r.body.faces)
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


def init_from_weights(model, path: str, faces=None) -> list[str]:
    """Load the parameters of a weights file (:func:`capenet.checkpoint.save_weights`) whose name
    and shape match ``model``'s (a motion model started from the shipped pose-only one: its new
    dynamic head keeps its initialisation; buffers such as the output mask come from the data).
    With the data's body ``faces`` (F, 3), weights trained on another mesh are refused (their
    mesh convolutions would load, shapes agreeing, onto other vertices). Returns the names
    loaded; SystemExit when nothing matches."""
    from cape_addon.core.npzio import load_npz

    try:
        d = load_npz(path)
    except Exception as exc:
        raise SystemExit(f"optim.init_weights: {path} is not a readable weights file ({exc})") from None
    own_faces = d.get("hierarchy/faces_0")
    if faces is not None and own_faces is not None and not np.array_equal(np.asarray(own_faces), np.asarray(faces)):
        raise SystemExit(f"optim.init_weights: {path} was trained on another mesh ({len(own_faces)} triangles, "
                         f"this data's body {len(faces)}); train this data from scratch (configs/scratch.toml, "
                         f"or configs/paper.toml for CAPE data)")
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


# ---------------------------------------------------------------- checkpoints: resume, save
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
    """Save the run at ``path`` (rank 0 alone): weights, optimisers, progress, RNG state, config
    and provenance (with the validation ``val`` where given), what :func:`resume` continues from."""
    if r.rank != 0:
        return
    a, B = r.args, r.cfg.optim.batch_size
    meta_data = {k: r.train_split.meta.get(k) for k in ("source", "seed", "generator_version", "vertex_count", "topology_hash")}
    # the sequences trained and validated on, so a bundle says what it learned from without the (local) data folder
    sequences = {"train": r.train_split.n_sequences, "val": r.val_split.n_sequences}
    hours = round((r.state["train_seconds"] + time.time() - r.t_start) / 3600, 3)
    st = {"model": r.model.state_dict(), "opt_g": r.opt_g.state_dict(), "opt_d": r.opt_d.state_dict() if r.opt_d else None,
          "opt_c": r.opt_c.state_dict() if r.opt_c else None, "model_kind": a.model,
          "progress": dict(r.state, train_seconds=r.state["train_seconds"] + time.time() - r.t_start),
          "rng": torch.get_rng_state(), "config": r.cfg.raw, "config_path": a.config,
          **({"rng_cuda": torch.cuda.get_rng_state(r.device)} if r.device.type == "cuda" else {}),
          "meta": {"provenance": {
              "data": {"path": os.path.relpath(os.path.abspath(a.data), ROOT), **meta_data,
                       "train_frames": len(r.train_split), "val_frames": len(r.val_split), "validation": r.val_rule,
                       "clothing_vertices": int(r.clothing.sum()), "sequences": sequences},
              "training": {"config": os.path.relpath(os.path.abspath(a.config), ROOT),
                           "settings": r.cfg.raw,  # the config's tables as read: the file may be a scratch copy
                           "epochs_done": r.state["epoch"],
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
    val = validate(r.model, r.val_split, r.device, r.clothing, edges=r.edges)
    at = r.state["epoch"] + r.state["step"] / steps_per_epoch
    with open(r.metrics_path, "a") as fh:
        fh.write(json.dumps({"kind": "val", "epoch": at, **val}) + "\n")
    key = val.get("ae_clothing_mm", val["ae_mean_mm"])
    if r.tb is not None:
        r.tb.scalars("val", val, r.state["global_step"])
        r.tb.image("val/decoded_frames", validation_picture(r), r.state["global_step"])
    folds = f", folds {val['folds_reconstruction_mm'] / val['folds_data_mm']:.0%} of the data's" if "folds_data_mm" in val else ""
    print(f"epoch {at:.2f}: val per-vertex error {key:.2f} mm on clothing vertices ({val['ae_mean_mm']:.2f} on all){folds}", flush=True)
    if key < r.state["best"]:
        r.state["best"], r.state["stale"] = key, 0
        checkpoint(r, os.path.join(r.args.run, "best.pt"), val)
    else:
        r.state["stale"] = r.state.get("stale", 0) + 1
    checkpoint(r, r.last_path, val)
    if time.time() - r.t_plot >= PLOT_EVERY_S:  # a long run's curves follow it; the run's end plots anyway
        plot_curves(r.args.run)
        r.t_plot = time.time()


# ---------------------------------------------------------------- one epoch
def epoch_order(r: Run, steps_per_epoch: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The training frames of the current epoch's batches, in order (seeded by the epoch), and the
    discriminator's own real examples (``optim.d_real_batch = "own"``, with a GAN loss) or None."""
    o, epoch, n = r.cfg.optim, r.state["epoch"], steps_per_epoch * r.cfg.optim.batch_size
    perm = np.random.default_rng(o.seed * 1000 + epoch).permutation(len(r.train_split))[:n]
    perm_d = None
    if o.d_real_batch == "own" and getattr(r.model, "discriminator", None) is not None and r.cfg.loss.gan > 0:
        perm_d = np.random.default_rng([o.seed, 1, epoch]).permutation(len(r.train_split))[:n]
    return perm, perm_d


def set_learning_rate(r: Run, at: float) -> float:
    """The schedule's rate at epoch ``at`` (fractional) on the generator's optimiser, the
    discriminator's (× ``d_lr_scale``) and the classifier's. Returns it."""
    o = r.cfg.optim
    lr = o.lr_at(at)
    for opt, scale in ((r.opt_g, 1.0), (r.opt_d, o.d_lr_scale), (r.opt_c, 1.0)):
        for g in (opt.param_groups if opt else []):
            g["lr"] = lr * scale
    return lr


def step_batches(r: Run, perm: np.ndarray, perm_d: np.ndarray | None, step: int) -> tuple[tuple, tuple | None]:
    """This rank's part of the batch of ``step`` (for CAPE with the frames its encoder sees) and
    of the discriminator's own real examples (or None), in the run's dtype."""
    a, o, epoch, B = r.args, r.cfg.optim, r.state["epoch"], r.cfg.optim.batch_size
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
    return batch, real


def optimiser_step(r: Run, nets: tuple, batch: tuple, real: tuple | None, step: int) -> dict:
    """One step of :func:`capenet.training.train_step` on ``nets`` (:func:`capenet.distributed.wrap_networks`).
    Returns its logged losses (this rank's); SystemExit where they stop being finite."""
    o = r.cfg.optim
    gen_ddp, disc_ddp, clf_ddp = nets
    try:
        return train_step(gen_ddp, getattr(r.model, "discriminator", None), batch, r.opt_g, r.opt_d, r.edges, r.cfg.loss,
                          disc_train=disc_ddp, grad_clip=o.grad_clip, clf=getattr(r.model, "latent_classifier", None),
                          clf_train=clf_ddp, opt_c=r.opt_c, normals=r.normals, scale=r.loss_scale, real=real,
                          fc_l2=o.fc_l2, fc=fc_kernels(r.model) if o.fc_l2 else None)
    except FloatingPointError as exc:
        raise SystemExit(f"epoch {r.state['epoch'] + 1} step {step}: {exc}") from None


def _step_text(parts: dict) -> str:
    return (f"rec {parts['recon'] * 1000:.2f} mm edge {parts['edge'] * 1000:.2f} mm kl {parts['kl']:.1f}"
            + (f" fold {parts['fold'] * 1000:.2f} mm" if "fold" in parts else "")
            + (f" G {parts['gan_g']:.2f} D {parts['gan_d']:.2f}" if "gan_g" in parts else "")
            + (f" adv {parts['adv_c']:.2f}" if "adv_c" in parts else ""))


def log_train(r: Run, mean: dict, at: float, lr: float) -> None:
    """A ``metrics.jsonl`` training row (and TensorBoard scalars): the losses ``mean`` over the
    steps since the last row, at epoch ``at``."""
    with open(r.metrics_path, "a") as fh:
        fh.write(json.dumps({"kind": "train", "epoch": at, "step": r.state["global_step"], "lr": lr, **mean}) + "\n")
    if r.tb is not None:
        r.tb.scalars("train", {**mean, "lr": lr, "epoch": at}, r.state["global_step"])


def train_epoch(r: Run, nets: tuple, steps_per_epoch: int, deadline) -> bool:
    """The rest of the current epoch (from ``state['step']``): a training step per batch, the
    losses logged every ``--log-every`` steps, ``last.pt`` every ``--ckpt-every``. Returns True
    where a time or step limit stopped it."""
    a, o, st = r.args, r.cfg.optim, r.state
    epoch = st["epoch"]  # the global batch of each step is o.batch_size; this rank trains on its part of it
    perm, perm_d = epoch_order(r, steps_per_epoch)
    prog = Progress(steps_per_epoch, every=a.log_every, quiet=r.rank != 0, start=st["step"])
    acc, nacc = {}, 0
    if r.rank == 0:
        print(f"epoch {epoch + 1}/{o.epochs} lr {o.lr_at(epoch):.2e}", flush=True)
    for step in range(st["step"], steps_per_epoch):
        lr = set_learning_rate(r, epoch + step / steps_per_epoch)
        parts = optimiser_step(r, nets, *step_batches(r, perm, perm_d, step), step)
        time_up = None
        if r.world > 1:  # the global batch's losses, and a time limit every rank stops at together
            parts, time_up = over_ranks(r, parts, bool(deadline and time.time() > deadline))
        for k, v in parts.items():
            acc[k] = acc.get(k, 0.0) + v
        nacc += 1
        st["step"] = step + 1
        st["global_step"] += 1
        prog.show(step + 1, _step_text(parts))
        if r.rank == 0 and (st["global_step"] % a.log_every == 0):
            log_train(r, {k: v / nacc for k, v in acc.items()}, epoch + (step + 1) / steps_per_epoch, lr)
            acc, nacc = {}, 0
        if r.rank == 0 and a.ckpt_every and st["global_step"] % a.ckpt_every == 0:
            checkpoint(r, r.last_path)
        if time_up is None:
            time_up = bool(deadline and time.time() > deadline)
        if time_up or (a.max_steps and st["global_step"] >= a.max_steps):
            return True
    return False


def end_epoch(r: Run, steps_per_epoch: int, stop: bool) -> bool:
    """After :func:`train_epoch`: at the epoch's end, and where a time or step limit stopped the
    run mid-epoch (so ``best.pt`` never misses the last hours of a stopped run),
    :func:`validate_and_checkpoint` and early stopping (``optim.patience``); else ``last.pt``
    alone. Returns whether the run stops."""
    st, o = r.state, r.cfg.optim
    end_of_epoch = st["step"] >= steps_per_epoch
    if end_of_epoch:
        st["epoch"] += 1
        st["step"] = 0
    if end_of_epoch or (stop and st["step"] > 0):
        validate_and_checkpoint(r, steps_per_epoch)
        if o.patience and st.get("stale", 0) >= o.patience:
            if r.rank == 0:
                print(f"early stop: {o.patience} validations without improvement", flush=True)
            stop = True
    else:
        checkpoint(r, r.last_path)
    return stop


# ---------------------------------------------------------------- the run
def _announce(r: Run) -> None:
    o = r.cfg.optim
    print(f"train {len(r.train_split)} frames, validation {len(r.val_split)} ({r.val_rule}), "
          f"{int(r.clothing.sum())} clothing vertices", flush=True)
    if r.world > 1:
        print(f"{r.world} processes ({r.device.type}, {dist.get_backend()}): batch {o.batch_size} = "
              f"{r.world} × {r.batch}", flush=True)


def _finish(r: Run) -> None:
    """The run's end: TensorBoard closed, the curves drawn, the process group left."""
    st = r.state
    if r.tb is not None:
        r.tb.close()
    if r.rank == 0:
        plot_curves(r.args.run)
        print(f"stopped at epoch {st['epoch']} step {st['step']} ({'done' if st['epoch'] >= r.cfg.optim.epochs else 'resume with --resume'})")
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def train(args) -> dict:
    """``make train``: :func:`setup`, :func:`resume`, then epochs of :func:`train_epoch`, each
    ending in :func:`end_epoch` (:func:`validate_and_checkpoint`), until the config's epochs, a
    limit or ``optim.patience`` validations without improvement."""
    r = setup(args)
    resume(r)
    if getattr(args, "tensorboard", "") and r.rank == 0:
        from .tblog import TensorBoard

        r.tb = TensorBoard(args.tensorboard, r.state["global_step"])
    nets = wrap_networks(r.model, args.model, r.rank, r.world, r.device)
    steps_per_epoch = len(r.train_split) // r.cfg.optim.batch_size
    if r.rank == 0:
        _announce(r)
    deadline = r.t_start + args.max_hours * 3600 if args.max_hours else None
    stop = False
    r.model.train()
    while r.state["epoch"] < r.cfg.optim.epochs and not stop:
        stop = end_epoch(r, steps_per_epoch, train_epoch(r, nets, steps_per_epoch, deadline))
    _finish(r)
    return r.state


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


if __name__ == "__main__":
    sys.exit(main())
