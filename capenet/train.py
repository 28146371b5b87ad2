"""Train CAPE (``make train``): the VAE-GAN of the paper with the schedule of a config file.

    python -m capenet.train --config configs/default.toml --data data/synthetic --run runs/default
    torchrun --nproc_per_node 4 -m capenet.train ...       (multi-GPU, DistributedDataParallel)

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

from cape_addon.core.body import CONDITION_JOINTS, Body

from .checkpoint import load_state, save_checkpoint
from .config import Config, load_config
from .data.layout import read_dataset
from .losses import mesh_edges
from .training import train_step
from .nn.model import CAPE, MeshAutoencoder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- data
class Split:
    """One phase of a packed dataset as batches of (disp (B,V,3), pose (B,126), outfit (B,4))."""

    def __init__(self, folder: str, phase: str):
        d = read_dataset(folder, phase)
        self.disp = d.disp  # memory-mapped
        rot = np.asarray(d.rot, np.float32).reshape(len(d.rot), 24, 9)
        self.pose = np.ascontiguousarray(rot[:, list(CONDITION_JOINTS)].reshape(len(rot), -1))
        self.outfit = np.asarray(d.clo_label, np.float32)
        self.seq = np.asarray(d.seq)
        self.meta = d.meta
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

    def batch(self, idx, device, other=None):
        """Frames ``idx`` (sorted) as (disp, pose, outfit); with ``other`` = (p, rng), a fourth
        tensor: for each frame, with probability p another random frame of its sequence
        (:meth:`same_sequence`), else the frame itself: what the encoder sees."""
        idx = np.sort(np.asarray(idx))
        out = (torch.from_numpy(np.ascontiguousarray(self.disp[idx], dtype=np.float32)).to(device),
               torch.from_numpy(self.pose[idx]).to(device), torch.from_numpy(self.outfit[idx]).to(device))
        if other is None:
            return out
        p, rng = other
        enc = np.where(rng.random(len(idx)) < p, self.same_sequence(idx, rng), idx)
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


def dataset_body(folder: str) -> Body:
    p = os.path.join(folder, "body.npz")
    if not os.path.isfile(p):
        raise SystemExit(f"{folder}: no body.npz (the template the displacements belong to)")
    return Body.load(p)


# ---------------------------------------------------------------- distributed
def dist_setup():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    rank = dist.get_rank() if dist.is_initialized() else 0
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


class _Gen(torch.nn.Module):
    """Encoder + decoder as one module (what DistributedDataParallel wraps for the G step)."""

    def __init__(self, cape):
        super().__init__()
        self.encoder, self.decoder = cape.encoder, cape.decoder

    def forward(self, x, pose, outfit):
        mu, logvar = self.encoder(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decoder(z, pose, outfit), mu, logvar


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
    ax[1].set_xlabel("epoch")
    ax[1].legend()
    ax[1].set_title("KL and adversarial losses")
    if va:
        ax[2].plot([r["epoch"] for r in va], [r["ae_mean_mm"] for r in va], "o-", label="val per-vertex error (mm)")
        ax[2].set_xlabel("epoch")
        ax[2].legend()
        ax[2].set_title("validation auto-encoding error")
    fig.tight_layout()
    fig.savefig(os.path.join(run_dir, "loss.png"), dpi=90)
    plt.close(fig)


@torch.no_grad()
def validate(model, split: Split, device, n_max=512, batch=32) -> dict:
    model.eval()
    idx = np.linspace(0, len(split) - 1, min(n_max, len(split))).astype(int)
    errs = []
    for s in range(0, len(idx), batch):
        x, pose, outfit = split.batch(idx[s:s + batch], device)
        mu, _ = model.encoder(x)
        rec = model.decoder(mu, pose, outfit)
        errs.append((rec - x).norm(dim=-1).flatten().cpu().numpy())
    e = np.concatenate(errs) * 1000
    model.train()
    return {"ae_mean_mm": float(e.mean()), "ae_median_mm": float(np.median(e)), "frames": int(len(idx))}


def make_optimizers(model, cfg: Config):
    """SGD (the paper) or Adam for the generator and, for CAPE, the discriminator at
    ``d_lr_scale`` × the generator's rate. Returns (opt_g, opt_d or None)."""
    o = cfg.optim
    disc = getattr(model, "discriminator", None)
    gen = [p for n, p in model.named_parameters() if not n.startswith("discriminator.")]
    if o.optimizer == "sgd":
        make = lambda params, lr: torch.optim.SGD(params, lr=lr, momentum=o.momentum, weight_decay=o.weight_decay)  # noqa: E731
    elif o.optimizer == "adam":
        make = lambda params, lr: torch.optim.Adam(params, lr=lr, weight_decay=o.weight_decay)  # noqa: E731
    else:
        raise SystemExit(f"unknown optimizer {o.optimizer!r} (sgd or adam)")
    return make(gen, o.lr), (make(disc.parameters(), o.lr * o.d_lr_scale) if disc is not None else None)


# ---------------------------------------------------------------- training
def train(args) -> dict:
    rank, world, local = dist_setup()
    cfg = load_config(args.config)
    o = cfg.optim
    if args.epochs:
        o.epochs = args.epochs
    device = torch.device(args.device or (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
    if device.type == "cpu" and args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(o.seed + rank)
    np.random.seed(o.seed)
    body = dataset_body(args.data)
    train_split = Split(args.data, "train")
    val_split = Split(args.data, "test")
    if train_split.disp.shape[1] != body.n_vertices:
        raise SystemExit(f"{args.data}: displacements have {train_split.disp.shape[1]} vertices, body.npz {body.n_vertices}")
    from .mesh import cached_hierarchy

    hier = cached_hierarchy(body.vertices, body.faces, os.path.join(ROOT, ".cache", "hierarchy"))
    if args.model == "coma":  # the unconditioned baseline: reconstruction and edge losses only
        model = MeshAutoencoder(hier, cfg.network).to(device)
        cfg.loss.kl, cfg.loss.gan = 0.0, 0.0
    else:
        model = CAPE(hier, cfg.network).to(device)
    edges = torch.as_tensor(mesh_edges(body.faces), device=device)
    opt_g, opt_d = make_optimizers(model, cfg)
    os.makedirs(args.run, exist_ok=True)
    last_path = os.path.join(args.run, "last.pt")
    state = {"epoch": 0, "step": 0, "global_step": 0, "best": math.inf, "train_seconds": 0.0}
    if args.resume and os.path.isfile(last_path):
        st = load_state(last_path)
        model.load_state_dict(st["model"])
        opt_g.load_state_dict(st["opt_g"])
        if opt_d is not None:
            opt_d.load_state_dict(st["opt_d"])
        state.update(st["progress"])
        torch.set_rng_state(st["rng"])
        if rank == 0:
            print(f"resumed {last_path}: epoch {state['epoch']}, step {state['step']}", flush=True)
    elif os.path.isfile(last_path) and not args.force:
        raise SystemExit(f"{last_path} exists: pass --resume to continue that run or --force to start over")
    gen = _Gen(model) if args.model == "cape" else model
    disc = getattr(model, "discriminator", None)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [device.index] if device.type == "cuda" else None
        gen_ddp = DDP(gen, device_ids=ids, broadcast_buffers=False)
        disc_ddp = DDP(disc, device_ids=ids, broadcast_buffers=False) if disc is not None else None
    else:
        gen_ddp, disc_ddp = gen, disc
    w = cfg.loss
    B = o.batch_size
    n = len(train_split)
    steps_per_epoch = n // (B * world)
    meta_data = {k: train_split.meta.get(k) for k in ("source", "seed", "generator_version", "vertex_count", "topology_hash")}
    metrics_path = os.path.join(args.run, "metrics.jsonl")
    t_start = time.time()
    deadline = t_start + args.max_hours * 3600 if args.max_hours else None
    stop = False

    def checkpoint(path, val=None):
        if rank != 0:
            return
        st = {"model": model.state_dict(), "opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict() if opt_d else None,
              "model_kind": args.model,
              "progress": dict(state, train_seconds=state["train_seconds"] + time.time() - t_start),
              "rng": torch.get_rng_state(), "config": cfg.raw, "config_path": args.config,
              "meta": {"provenance": {
                  "data": {"path": os.path.relpath(os.path.abspath(args.data), ROOT), **meta_data,
                           "train_frames": n, "test_frames": len(val_split)},
                  "training": {"config": os.path.relpath(os.path.abspath(args.config), ROOT), "epochs_done": state["epoch"],
                               "steps": state["global_step"], "batch_size": B, "world_size": world,
                               "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
                               "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
                               "hours": round((state["train_seconds"] + time.time() - t_start) / 3600, 3),
                               "finished": datetime.datetime.now().isoformat(timespec="seconds")}},
                  "metrics": {"val": val} if val else {}}}
        save_checkpoint(path, st)

    model.train()
    while state["epoch"] < o.epochs and not stop:
        epoch = state["epoch"]
        perm = np.random.default_rng(o.seed * 1000 + epoch).permutation(n)
        perm = perm[rank::world][:steps_per_epoch * B]
        prog = Progress(steps_per_epoch, every=args.log_every, quiet=rank != 0, start=state["step"])
        acc, nacc = {}, 0
        if rank == 0:
            print(f"epoch {epoch + 1}/{o.epochs} lr {o.lr_at(epoch):.2e}", flush=True)
        for step in range(state["step"], steps_per_epoch):
            lr = o.lr_at(epoch + step / steps_per_epoch)
            for g in opt_g.param_groups:
                g["lr"] = lr
            for g in (opt_d.param_groups if opt_d else []):
                g["lr"] = lr * o.d_lr_scale
            other = None
            if o.encode_other_frame > 0 and args.model == "cape":
                other = (o.encode_other_frame, np.random.default_rng([o.seed, rank, epoch, step]))
            batch = train_split.batch(perm[step * B:(step + 1) * B], device, other)
            try:
                parts = train_step(gen_ddp, disc, batch, opt_g, opt_d, edges, w, disc_train=disc_ddp, grad_clip=o.grad_clip)
            except FloatingPointError as exc:
                raise SystemExit(f"epoch {epoch + 1} step {step}: {exc}") from None
            for k, v in parts.items():
                acc[k] = acc.get(k, 0.0) + v
            nacc += 1
            state["step"] = step + 1
            state["global_step"] += 1
            prog.show(step + 1, f"rec {parts['recon'] * 1000:.2f} mm edge {parts['edge'] * 1000:.2f} mm kl {parts['kl']:.1f}"
                      + (f" G {parts['gan_g']:.2f} D {parts['gan_d']:.2f}" if "gan_g" in parts else ""))
            if rank == 0 and (state["global_step"] % args.log_every == 0):
                with open(metrics_path, "a") as fh:
                    fh.write(json.dumps({"kind": "train", "epoch": epoch + (step + 1) / steps_per_epoch,
                                         "step": state["global_step"], "lr": lr,
                                         **{k: v / nacc for k, v in acc.items()}}) + "\n")
                acc, nacc = {}, 0
            if rank == 0 and args.ckpt_every and state["global_step"] % args.ckpt_every == 0:
                checkpoint(last_path)
            if deadline and time.time() > deadline:
                stop = True
                break
            if args.max_steps and state["global_step"] >= args.max_steps:
                stop = True
                break
        end_of_epoch = state["step"] >= steps_per_epoch
        if end_of_epoch:
            state["epoch"] += 1
            state["step"] = 0
        if end_of_epoch or (stop and state["step"] > 0):
            # validate at every epoch end, and where a time or step limit stops the run mid-epoch
            # (so best.pt never misses the last hours of a stopped run)
            val = validate(model, val_split, device) if rank == 0 else None
            if rank == 0:
                at = state["epoch"] + state["step"] / steps_per_epoch
                with open(metrics_path, "a") as fh:
                    fh.write(json.dumps({"kind": "val", "epoch": at, **val}) + "\n")
                print(f"epoch {at:.2f}: val per-vertex error {val['ae_mean_mm']:.2f} mm (median {val['ae_median_mm']:.2f})", flush=True)
                if val["ae_mean_mm"] < state["best"]:
                    state["best"] = val["ae_mean_mm"]
                    checkpoint(os.path.join(args.run, "best.pt"), val)
                checkpoint(last_path, val)
                plot_curves(args.run)
        else:
            checkpoint(last_path)
    if rank == 0:
        plot_curves(args.run)
        print(f"stopped at epoch {state['epoch']} step {state['step']} ({'done' if state['epoch'] >= o.epochs else 'resume with --resume'})")
    if dist.is_initialized():
        dist.destroy_process_group()
    return state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="train CAPE")
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "default.toml"))
    ap.add_argument("--data", required=True, help="packed dataset folder (make data, or capenet.data.cape_reader)")
    ap.add_argument("--run", required=True, help="run folder (checkpoints, metrics, plots)")
    ap.add_argument("--model", choices=["cape", "coma"], default="cape",
                    help="cape: the VAE-GAN; coma: the unconditioned mesh-autoencoder baseline")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true", help="start over even if the run folder has a checkpoint")
    ap.add_argument("--epochs", type=int, default=0, help="override the config's epochs")
    ap.add_argument("--max-steps", type=int, default=0)
    ap.add_argument("--max-hours", type=float, default=0.0, help="stop cleanly (checkpoint) after this long")
    ap.add_argument("--device", default="")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--smpl-model", default="", help="with a CAPE release as --data: your licensed SMPL model file")
    ap.add_argument("--faces", default="", help="with a CAPE release as --data: the triangle list (.obj/.ply/.npy)")
    ap.add_argument("--cape-out", default=os.path.join(ROOT, "data", "cape"), help="where a CAPE release is converted to")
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
    from .data import cape_reader

    if not smpl_model:
        raise SystemExit(f"{folder} is not a packed dataset; if it is a CAPE release, also give --smpl-model "
                         "(make train DATA=... SMPL_MODEL=...) so the reader can build the SMPL-topology body")
    out = os.path.join(out_root or os.path.join(ROOT, "data", "cape"), os.path.basename(os.path.normpath(folder)))
    try:
        cape_reader.convert(folder, out, smpl_model=smpl_model, faces=faces or None, log=print)
    except cape_reader.CapeDataError as exc:
        raise SystemExit(f"cape_reader: {exc}") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
