"""Training in several processes (``torchrun``, DistributedDataParallel: NCCL on GPUs, gloo on
the CPU): each process's device, the process group, the generator module whose noise is drawn
for the global batch, the wrapping of the networks and the losses averaged over the ranks.
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist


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


def over_ranks(r, parts: dict, flag: bool) -> tuple[dict, bool]:
    """The step's logged losses averaged over the ranks (the global batch's: each rank's are
    means over equal parts) and whether ``flag`` is set on any rank (one all-reduce)."""
    keys = list(parts)
    t = torch.tensor([parts[k] for k in keys] + [float(flag)], dtype=torch.float64, device=r.device)
    dist.all_reduce(t)
    vals = t.tolist()
    return {k: v / r.world for k, v in zip(keys, vals)}, vals[-1] > 0


def wrap_networks(model, model_kind: str, rank: int, world: int, device: torch.device) -> tuple:
    """(generator, discriminator, latent classifier) as the training steps train them: the
    generator :class:`_Gen` for CAPE (the model itself for the CoMA-style baseline), the others
    None where the model has none; each in DistributedDataParallel where ``world`` > 1."""
    gen = _Gen(model, rank, world) if model_kind == "cape" else model
    disc = getattr(model, "discriminator", None)
    clf = getattr(model, "latent_classifier", None)
    if world == 1:
        return gen, disc, clf
    import inspect

    from torch.nn.parallel import DistributedDataParallel as DDP

    # every rank holds the same weights (same seed, or the same last.pt), DDP broadcasts rank
    # 0's anyway; the gradients of all three networks are averaged over the ranks, which with
    # equal parts and mean losses is the gradient of the global batch. The baseline's encoder
    # leaves fc_logvar unused (find_unused_parameters keeps its gradient None, as without DDP).
    # The buffers (mesh graph, output mask) are alike everywhere: not re-sent every forward.
    kw = {"device_ids": [device.index] if device.type == "cuda" else None}
    kw["forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(DDP).parameters else "broadcast_buffers"] = False
    return (DDP(gen, find_unused_parameters=model_kind == "coma", **kw), DDP(disc, **kw) if disc is not None else None,
            DDP(clf, **kw) if clf is not None else None)
