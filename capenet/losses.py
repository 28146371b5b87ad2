"""CAPE's training losses (cape-spec "Losses and optimiser"). Shapes channels-last, metres."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class LossWeights:
    """Weights of the generator's losses. ``unit`` is the length unit the reconstruction and
    edge losses are measured in ("m" or "mm"): the paper gives the weights but not the unit,
    and with mean L1 in metres (~0.003) the KL term (8e-4 × tens of nats) outweighs the
    reconstruction so much that the posterior collapses (measured: KL 0.007 nats after an
    epoch); in millimetres the same weights leave z carrying the garment's style."""

    recon: float = 1.0
    edge: float = 1.0
    kl: float = 8e-4
    gan: float = 0.1
    unit: str = "m"

    @property
    def length_scale(self) -> float:
        if self.unit not in ("m", "mm"):
            raise ValueError(f"loss unit must be 'm' or 'mm', got {self.unit!r}")
        return 1000.0 if self.unit == "mm" else 1.0


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of a triangle list (F, 3)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


def recon_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error of displacements (B, V, 3)."""
    return (pred - target).abs().mean()


def edge_loss(pred: torch.Tensor, target: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Mean over edges of |edge(pred clothed) − edge(true clothed)| (Euclidean).

    The clothed mesh is template + displacements, so the template cancels:
    edge(T + d̂) − edge(T + d) = edge(d̂) − edge(d).
    """
    diff = pred - target
    ev = diff[:, edges[:, 0]] - diff[:, edges[:, 1]]
    return ev.norm(dim=-1).mean()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) ‖ N(0, I)), summed over latent dimensions, mean over the batch."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean()


def gan_loss(logits: torch.Tensor, real: bool) -> torch.Tensor:
    """Sigmoid cross-entropy of a patch map (B, P) against all-real or all-fake labels."""
    target = torch.ones_like(logits) if real else torch.zeros_like(logits)
    return F.binary_cross_entropy_with_logits(logits, target)
