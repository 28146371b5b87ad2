"""CAPE's training losses (cape-spec "Losses and optimiser"). Shapes channels-last, metres."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cape_addon.core.geometry import mesh_edges  # noqa: F401 (the edge loss's edges; train imports it from here)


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
    unit: str = "m"  # "m", "mm", or "std": per vertex and coordinate, in units of the training split's std
    # weight of the encoder's confusion loss against the latent outfit classifier (cross-entropy
    # of the classifier's prediction against the uniform distribution over outfits): 0 in the
    # paper. Above 0 the code carries no outfit information, so a code drawn from N(0, I) takes
    # its garment type from the outfit label (Fader-network style adversary, Lample et al. 2017)
    adv: float = 0.0
    # weight of the inside penalty: the mean inward normal component (same unit as recon) of the
    # decoded displacements, against the body's rest normals; 0 in the paper. Cloth never lies
    # inside the body, so this costs the fit nothing and keeps the raw output out of the skin
    inside: float = 0.0
    # weight of the fold loss (same unit as recon): per vertex, the difference in magnitude
    # between the uniform mesh Laplacian of the decoded and of the true displacements
    # (:func:`fold_loss`); 0 in the paper. An L1 loss is minimised by the median garment, which
    # smooths away every fold whose place the inputs do not fix; this term asks for as much
    # fold as the data has at each vertex, whatever its phase (what the paper's discriminator
    # was to add, and in this project's runs did not: it sat at chance)
    fold: float = 0.0
    # the discriminator's targets smoothed: real 1 − s, fake s, and the generator's adversarial
    # target 1 − s (the official code: 0.1; 0: hard labels)
    label_smoothing: float = 0.0

    def __post_init__(self):
        if self.unit not in ("m", "mm", "std"):
            raise ValueError(f"loss unit must be 'm', 'mm' or 'std', got {self.unit!r}")
        if not 0.0 <= self.label_smoothing < 0.5:
            raise ValueError(f"label_smoothing must be in [0, 0.5), got {self.label_smoothing!r}")

    @property
    def length_scale(self) -> float:
        """Metres → the loss unit for "m" and "mm"; 1.0 for "std", whose scale is per vertex
        (1 / the training std, set by capenet.train)."""
        return 1000.0 if self.unit == "mm" else 1.0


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


def gan_loss(logits: torch.Tensor, real: bool, smoothing: float = 0.0) -> torch.Tensor:
    """Sigmoid cross-entropy of a patch map (B, P) against all-real (1 − smoothing) or all-fake
    (smoothing) labels."""
    target = torch.full_like(logits, 1.0 - smoothing if real else smoothing)
    return F.binary_cross_entropy_with_logits(logits, target)


def confusion_loss(logits: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of class logits (B, K) against the uniform distribution: log K when the
    prediction says nothing, larger the more confident it is (what the encoder minimises)."""
    return -F.log_softmax(logits, dim=-1).mean()


def classifier_loss(logits: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of class logits (B, K) against one-hot labels (B, K)."""
    return F.cross_entropy(logits, onehot.argmax(-1))


def inside_penalty(pred: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Mean over vertices of how far displacements (B, V, 3) point into the body along the rest
    normals (V, 3): relu(−d·n)."""
    return torch.relu(-(pred * normals[None]).sum(-1)).mean()


def uniform_laplacian(d: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """The uniform mesh Laplacian of displacement fields (B, V, 3): each vertex's displacement
    minus the mean of its mesh neighbours' (``edges`` (E, 2), each undirected edge once), in
    the unit of ``d``. The same operator as ``capenet.evaluate.fold_measure``."""
    a, b = edges[:, 0], edges[:, 1]
    degree = torch.bincount(edges.reshape(-1), minlength=d.shape[1]).clamp(min=1).to(d.dtype)
    s = torch.zeros_like(d).index_add(1, a, d[:, b]).index_add(1, b, d[:, a])
    return d - s / degree[None, :, None]


def fold_loss(pred: torch.Tensor, target: torch.Tensor, edges: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Mean over vertices of | ‖L d̂‖ − ‖L d‖ |, L the uniform Laplacian (:func:`uniform_laplacian`)
    of displacements (B, V, 3): how far the decoded field's local fold energy is from the
    true one's at each vertex, whatever the folds' phase (a fold shifted by half a wavelength
    costs nothing here, a smoothed one costs its whole amplitude)."""
    lp = (uniform_laplacian(pred, edges).pow(2).sum(-1) + eps).sqrt()
    lt = uniform_laplacian(target, edges).norm(dim=-1)
    return (lp - lt).abs().mean()
