"""The CAPE network (Ma et al., CVPR 2020, supplementary S1.1) on any mesh hierarchy.

Public inputs and outputs are example-major; inside, features are vertex-major ``(V, B, C)``
(see :mod:`capenet.nn.graph`). With B examples and V_l vertices at level l of the hierarchy:

* displacements ``x``: (B, V_0, 3) metres, in the body's canonical rest pose;
* pose ``θ``: (B, 126): the 14 conditioning joints' local rotation matrices, row-major;
* outfit ``c``: (B, n_outfits) one-hot;
* latent ``z``: (B, nz).

Encoder, decoder and discriminator use levels 0..3, 3..0 and 0..4 of the hierarchy; the paper's
SMPL sizes are 6890, 3445, 1723, 862, 431.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .graph import ChebConv, GroupNorm, MeshGraph, VertexLinear, linear


@dataclass
class CapeConfig:
    """Network sizes. Defaults are the paper's (S1.1, cape-spec)."""

    nz: int = 18
    pose_dim: int = 126
    pose_hidden: int = 63
    pose_emb: int = 24
    n_outfits: int = 4
    outfit_emb: int = 8
    K: int = 2  # Chebyshev terms in the generator
    Kd: int = 3  # Chebyshev terms in the discriminator
    leaky_slope: float = 0.1
    # encoder: one list of CONVBlock widths per level 0..3; DS between levels
    enc_channels: list = field(default_factory=lambda: [[64], [64, 128], [128, 256], [256, 512, 512]])
    enc_out: int = 64  # 1x1 conv before the FC heads
    dec_fc: int = 64  # channels per node after the decoder's FC
    dec_channels: list = field(default_factory=lambda: [512, 256, 128, 64])  # levels 3, 2, 1, 0
    dec_blocks: int = 2  # CResBlocks per level
    disc_channels: list = field(default_factory=lambda: [64, 64, 128, 128])  # levels 0..3, DS after each
    # the encoder's input (displacements in metres, a few mm to cm) is multiplied by this first.
    # 1 is the literal network; the encoder has no normalisation, so at 1 its first layers see
    # inputs ~0.005 and (trained with Adam, whose steps ignore gradient scale) learn no code:
    # every frame encodes to the same mean. 100 feeds it centimetres.
    enc_input_scale: float = 1.0
    # the decoder's output is multiplied by this last (the same problem at the other end: at 1
    # its last layers must produce values ~0.005 m, and Adam's fixed-size steps on weights of
    # that size leave a noise floor of several mm). 0.01 lets it produce centimetres.
    dec_output_scale: float = 1.0
    # which vertices the decoder may move: "none" (every vertex, the paper's network);
    # "clothed" (vertices some training garment covers; the others, head, hands and feet, are
    # fixed to zero, as the official demo zeroes them); "outfit" (per outfit type, the vertices
    # some training garment of that type covers: the outfit label alone decides where there can
    # be cloth, e.g. no sleeve on the forearm of a short-sleeved outfit); "clothing" (the
    # vertices the dataset names as clothing vertices, CAPE's clothing_verts_idx: head, fingers
    # and toes fixed to zero as the official demo zeroes them; "clothed" where the dataset names
    # none). The mask itself is
    # data (the decoder's ``out_mask`` buffer, set from the training split by capenet.train).
    output_mask: str = "none"
    # the hidden width of the latent outfit classifier (CAPE.latent_classifier), the adversary
    # that keeps the outfit out of the code when LossWeights.adv > 0
    classifier_hidden: int = 64
    # "vertex": the network works on displacements normalised per vertex and coordinate by the
    # training split's mean and std (the official CAPE code's data normalisation): the encoder
    # and the discriminator see (x − mean) / std, the decoder produces that and returns
    # y · std + mean (metres, before the output mask). The statistics are data (buffers
    # ``norm_mean``/``norm_std`` (V, 3) of the three networks, set by capenet.train). "none": raw.
    normalize: str = "none"
    # a LeakyReLU after the decoder's FC layer (the official code; the supplementary is silent)
    dec_fc_act: bool = False
    # the condition tiled into the decoder's output Chebyshev layer as well (the official code
    # concatenates it after every decoder block, the last one included)
    cond_into_output: bool = False
    # the motion input (cape_addon.core.conditioning): 0 = none (the paper's pose-only decoder).
    # With a window, the decoder's pose input carries [pose (pose_dim) | motion (motion_size) |
    # dynamics (1)] and its output is static(z, θ, c) + dynamics · dynamic(z, θ, motion, c): a
    # dynamic head (an MLP of motion, pose, outfit and code to dyn_basis coefficients of a learned
    # per-vertex displacement basis) summed with the pose-only network, so that at dynamics 0 the
    # output is exactly the pose-only model's
    motion_window_s: float = 0.0
    motion_rate: float = 15.0
    dyn_hidden: int = 256
    dyn_basis: int = 64

    def __post_init__(self):
        if self.output_mask not in ("none", "clothed", "outfit", "clothing"):
            raise ValueError(f"output_mask must be 'none', 'clothed', 'outfit' or 'clothing', got {self.output_mask!r}")
        if self.normalize not in ("none", "vertex"):
            raise ValueError(f"normalize must be 'none' or 'vertex', got {self.normalize!r}")

    @property
    def cond_dim(self) -> int:
        return self.pose_emb + self.outfit_emb

    def motion_spec(self):
        """The :class:`cape_addon.core.conditioning.MotionSpec` of the motion input, or None."""
        if not self.motion_window_s:
            return None
        from cape_addon.core.body import CONDITION_JOINTS, SMPL_JOINT_NAMES
        from cape_addon.core.conditioning import MotionSpec

        samples = int(round(self.motion_window_s * self.motion_rate))
        return MotionSpec(self.motion_window_s, self.motion_rate, samples,
                          tuple(SMPL_JOINT_NAMES[i] for i in CONDITION_JOINTS))

    @property
    def motion_size(self) -> int:
        spec = self.motion_spec()
        return 0 if spec is None else spec.size

    @property
    def condition_size(self) -> int:
        """Width of the decoder's pose input: the pose, and with a motion input also the motion
        and the dynamics amount."""
        return self.pose_dim + (self.motion_size + 1 if self.motion_size else 0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CapeConfig":
        return cls(**d)


#: the smallest per-vertex std a normalised network divides by (metres): vertices that (nearly)
#: never move, e.g. bare vertices of a masked dataset, would otherwise blow up the loss
NORM_STD_FLOOR = 1e-4


def _add_norm_buffers(module: nn.Module, cfg: CapeConfig, n_vertices: int) -> None:
    module.normalized = cfg.normalize == "vertex"
    if module.normalized:
        module.register_buffer("norm_mean", torch.zeros(n_vertices, 3))
        module.register_buffer("norm_std", torch.ones(n_vertices, 3))


def displacement_stats(disp, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex, per-coordinate mean and std (V, 3) metres of displacements (N, V, 3) (a
    memory-mapped array is read in chunks; float64 sums), the std floored at
    :data:`NORM_STD_FLOOR`."""
    n = len(disp)
    s = np.zeros(disp.shape[1:], np.float64)
    for i in range(0, n, chunk):
        s += np.asarray(disp[i:i + chunk], np.float64).sum(0)
    mean = s / n
    ss = np.zeros_like(s)
    for i in range(0, n, chunk):
        ss += ((np.asarray(disp[i:i + chunk], np.float64) - mean) ** 2).sum(0)
    std = np.sqrt(ss / n)
    return mean.astype(np.float32), np.maximum(std, NORM_STD_FLOOR).astype(np.float32)


def set_normalization(model: nn.Module, mean, std) -> None:
    """Copy the training split's statistics (V, 3) into every normalised network of ``model``."""
    for m in model.modules():
        if getattr(m, "normalized", False):
            m.norm_mean.copy_(torch.as_tensor(mean, dtype=m.norm_mean.dtype))
            m.norm_std.copy_(torch.as_tensor(std, dtype=m.norm_std.dtype))


class ConditionModule(nn.Module):
    """θ (B, 126) → FC 63 → LReLU → FC 24; c (B, 4) → FC 8. Returns (B, 24 + 8)."""

    def __init__(self, cfg: CapeConfig):
        super().__init__()
        self.pose = nn.Sequential(
            nn.Linear(cfg.pose_dim, cfg.pose_hidden), nn.LeakyReLU(cfg.leaky_slope), nn.Linear(cfg.pose_hidden, cfg.pose_emb)
        )
        self.outfit = nn.Linear(cfg.n_outfits, cfg.outfit_emb)

    def forward(self, pose: torch.Tensor, outfit: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pose(pose), self.outfit(outfit)], dim=-1)


def tile(cond: torch.Tensor, n: int) -> torch.Tensor:
    """(B, C) → (n, B, C): the same condition on every vertex."""
    return cond[None].expand(n, -1, -1)


class DynamicHead(nn.Module):
    """The dynamic part of a motion decoder: (z, θ, motion, c) → (B, V, 3) metres.

    An MLP (LeakyReLU) of the concatenated inputs gives ``dyn_basis`` coefficients of a learned
    displacement basis (dyn_basis, V, 3) (in centimetres, like the decoder's output scale): what
    the motion adds to the pose-only clothing (a hem that lags or swings, a sleeve that flies out),
    with amplitudes that depend on the pose, the garment and its code. Zero-initialised last
    layer: an untrained head adds nothing."""

    def __init__(self, cfg: CapeConfig, n_vertices: int):
        super().__init__()
        n_in = cfg.nz + cfg.pose_dim + cfg.motion_size + cfg.n_outfits
        h = cfg.dyn_hidden
        self.mlp = nn.Sequential(nn.Linear(n_in, h), nn.LeakyReLU(cfg.leaky_slope), nn.Linear(h, h),
                                 nn.LeakyReLU(cfg.leaky_slope), nn.Linear(h, cfg.dyn_basis))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.basis = nn.Parameter(torch.randn(cfg.dyn_basis, n_vertices * 3) / np.sqrt(cfg.dyn_basis))

    def forward(self, z, pose, motion, outfit):
        a = self.mlp(torch.cat([z, pose, motion, outfit], dim=-1))
        return (0.01 * (a @ self.basis)).reshape(z.shape[0], -1, 3)


class ConvBlock(nn.Module):
    """CONVBlock: Chebyshev conv + bias + LeakyReLU."""

    def __init__(self, graph, level, c_in, c_out, K, slope):
        super().__init__()
        self.conv = ChebConv(graph, level, c_in, c_out, K)
        self.act = nn.LeakyReLU(slope)
        # variance-preserving (He) initialisation: these blocks have no normalisation, and with
        # PyTorch's default init (std 1/sqrt(3·fan_in)) the input-dependent part of the signal
        # shrinks ~3× per block: after the encoder's 8 blocks every input gave the same code
        nn.init.kaiming_normal_(self.conv.lin.weight, a=slope, nonlinearity="leaky_relu")
        nn.init.zeros_(self.conv.lin.bias)

    def forward(self, x):
        return self.act(self.conv(x))


class CResBlock(nn.Module):
    """Conditional residual block (Kolotouros et al. 2019 graph residual block, CAPE S1.1).

    (V_in, B, i) → [upsample] → concat tiled condition → (V, B, i + cond)
    → GN → ReLU → linear (j/2) → GN → ReLU → Chebyshev (j/2) → GN → ReLU → linear (j),
    plus the concatenated input through a linear layer (its width never equals j).

    :meth:`forward` computes exactly this without building the tiled concatenation: the
    condition is the same on every vertex, so its normalised channels are per-example constants
    and their share of the first linear layer and of the skip layer is a per-example bias
    (:class:`GroupNorm` with ``const``). :meth:`forward_concat` is the literal version (tests).
    """

    def __init__(self, graph, level, c_in, c_out, cond_dim, K, upsample_from: int | None = None):
        super().__init__()
        self.graph, self.level, self.upsample_from = graph, level, upsample_from
        self.c_in = c_in
        c = c_in + cond_dim
        mid = c_out // 2
        self.norm1, self.lin1 = GroupNorm(c), VertexLinear(c, mid)
        self.norm2, self.conv = GroupNorm(mid), ChebConv(graph, level, mid, mid, K)
        self.norm3, self.lin2 = GroupNorm(mid), VertexLinear(mid, c_out)
        self.skip = VertexLinear(c, c_out)
        self.relu = nn.ReLU()

    def _tail(self, y):
        y = self.conv(self.relu(self.norm2(y)))
        return self.lin2(self.relu(self.norm3(y)))

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        if self.upsample_from is not None:
            x = self.graph.upsample(x, self.level)
        if cond is None:  # unconditioned block (the CoMA-style baseline)
            return self._tail(self.lin1(self.relu(self.norm1(x)))) + self.skip(x)
        i = self.c_in
        xn, cn = self.norm1(x, cond)
        y = linear(self.relu(xn), self.lin1.weight[:, :i])
        y = y + torch.nn.functional.linear(self.relu(cn), self.lin1.weight[:, i:], self.lin1.bias)[None]
        skip = linear(x, self.skip.weight[:, :i])
        skip = skip + torch.nn.functional.linear(cond, self.skip.weight[:, i:], self.skip.bias)[None]
        return self._tail(y) + skip

    def forward_concat(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The block as the paper writes it: tile, concatenate, normalise (reference)."""
        if self.upsample_from is not None:
            x = self.graph.upsample(x, self.level)
        h = torch.cat([x, tile(cond, x.shape[0])], dim=-1)
        y = self.lin1(self.relu(self.norm1(h)))
        return self._tail(y) + self.skip(h)


class Encoder(nn.Module):
    """Displacements (B, V_0, 3) → (mean (B, nz), log-variance (B, nz)). Unconditioned."""

    def __init__(self, graph: MeshGraph, cfg: CapeConfig):
        super().__init__()
        self.graph = graph
        blocks, c = [], 3
        for level, widths in enumerate(cfg.enc_channels):
            for w in widths:
                blocks.append(ConvBlock(graph, level, c, w, cfg.K, cfg.leaky_slope))
                c = w
        self.blocks = nn.ModuleList(blocks)
        self.levels = [lvl for lvl, ws in enumerate(cfg.enc_channels) for _ in ws]
        self.out_level = len(cfg.enc_channels) - 1
        self.conv1x1 = VertexLinear(c, cfg.enc_out)
        n = graph.sizes[self.out_level] * cfg.enc_out
        self.fc_mu = nn.Linear(n, cfg.nz)
        self.fc_logvar = nn.Linear(n, cfg.nz)
        self.input_scale = float(cfg.enc_input_scale)
        _add_norm_buffers(self, cfg, graph.sizes[0])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, V, 3) displacements, metres → mean, log-variance (B, nz) each."""
        if self.normalized:
            x = (x - self.norm_mean) / self.norm_std
        x = x.transpose(0, 1)  # (B, V, 3) -> (V, B, 3)
        if self.input_scale != 1.0:
            x = x * self.input_scale
        level = 0
        for blk, lvl in zip(self.blocks, self.levels):
            while level < lvl:
                x = self.graph.downsample(x, level)
                level += 1
            x = blk(x)
        h = self.conv1x1(x).transpose(0, 1).flatten(1)  # (B, V_3 * enc_out)
        return self.fc_mu(h), self.fc_logvar(h)


class Decoder(nn.Module):
    """(z (B, nz), θ (B, 126), c (B, n_outfits)) → displacements (B, V_0, 3) metres.

    ``conditioned=False`` drops the condition module and the tiled conditions (an
    unconditioned mesh decoder, for the CoMA-style baseline): then ``pose``/``outfit`` are
    ignored and may be None."""

    def __init__(self, graph: MeshGraph, cfg: CapeConfig, conditioned: bool = True):
        super().__init__()
        self.graph, self.cfg, self.conditioned = graph, cfg, conditioned
        cond_dim = cfg.cond_dim if conditioned else 0
        self.cond = ConditionModule(cfg) if conditioned else None
        self.top = len(cfg.dec_channels) - 1  # coarsest level used (3)
        self.fc = nn.Linear(cfg.nz + cond_dim, graph.sizes[self.top] * cfg.dec_fc)
        self.conv1x1 = VertexLinear(cfg.dec_fc, cfg.dec_channels[0])
        blocks, c = [], cfg.dec_channels[0]
        for i, w in enumerate(cfg.dec_channels):
            level = self.top - i
            for b in range(cfg.dec_blocks):
                up = level + 1 if (b == 0 and i > 0) else None
                blocks.append(CResBlock(graph, level, c, w, cond_dim, cfg.K, upsample_from=up))
                c = w
        self.blocks = nn.ModuleList(blocks)
        self.cond_into_output = bool(cfg.cond_into_output and conditioned)
        self.out_conv = ChebConv(graph, 0, c + (cond_dim if self.cond_into_output else 0), 3, cfg.K, bias=False)
        self.out_bias = nn.Parameter(torch.zeros(graph.sizes[0], 3))
        self.output_scale = float(cfg.dec_output_scale)
        self.fc_act = nn.LeakyReLU(cfg.leaky_slope) if cfg.dec_fc_act else None
        _add_norm_buffers(self, cfg, graph.sizes[0])
        # (n_outfits, V) 0/1: where each outfit type may have cloth (cfg.output_mask; row 0 for
        # the unconditioned decoder); all ones until set from data
        self.masked = cfg.output_mask != "none"
        self.register_buffer("out_mask", torch.ones(cfg.n_outfits if conditioned else 1, graph.sizes[0]))
        self.dynamic = DynamicHead(cfg, graph.sizes[0]) if (conditioned and cfg.motion_size) else None

    def split_condition(self, pose: torch.Tensor):
        """The decoder's pose input → (pose (B, pose_dim), motion (B, D) or None, dynamics (B, 1)
        or None)."""
        if self.dynamic is None:
            return pose, None, None
        P, D = self.cfg.pose_dim, self.cfg.motion_size
        return pose[:, :P], pose[:, P:P + D], pose[:, P + D:P + D + 1]

    def forward(self, z: torch.Tensor, pose: torch.Tensor | None = None, outfit: torch.Tensor | None = None) -> torch.Tensor:
        motion = dynamics = None
        if self.conditioned:
            pose, motion, dynamics = self.split_condition(pose)
        cond = self.cond(pose, outfit) if self.conditioned else None
        h = torch.cat([z, cond], dim=-1) if cond is not None else z
        x = self.fc(h)
        if self.fc_act is not None:
            x = self.fc_act(x)
        x = x.reshape(z.shape[0], self.graph.sizes[self.top], self.cfg.dec_fc)
        x = self.conv1x1(x.transpose(0, 1))  # (V_3, B, 512)
        for blk in self.blocks:
            x = blk(x, cond)
        out = self.out_conv(x, cond if self.cond_into_output else None) + self.out_bias[:, None, :]
        if self.output_scale != 1.0:
            out = out * self.output_scale
        out = out.transpose(0, 1)
        if self.normalized:
            out = out * self.norm_std + self.norm_mean
        if self.dynamic is not None:
            out = out + dynamics[..., None] * self.dynamic(z, pose, motion, outfit)
        if self.masked:
            m = outfit @ self.out_mask if self.conditioned else self.out_mask
            out = out * m[..., None]
        return out


class Discriminator(nn.Module):
    """Patch discriminator: (x (B, V_0, 3), θ, c) → logits (B, V_4) (1 × 431 nodes for SMPL)."""

    def __init__(self, graph: MeshGraph, cfg: CapeConfig):
        super().__init__()
        self.graph = graph
        self.cond = ConditionModule(cfg)
        self.pose_dim = cfg.pose_dim
        blocks, c = [], 3 + cfg.cond_dim
        for level, w in enumerate(cfg.disc_channels):
            blocks.append(ConvBlock(graph, level, c, w, cfg.Kd, cfg.leaky_slope))
            c = w
        self.blocks = nn.ModuleList(blocks)
        self.out_level = len(cfg.disc_channels)
        self.out_conv = ChebConv(graph, self.out_level, c, 1, cfg.Kd)
        _add_norm_buffers(self, cfg, graph.sizes[0])

    def forward(self, x: torch.Tensor, pose: torch.Tensor, outfit: torch.Tensor) -> torch.Tensor:
        cond = self.cond(pose[:, :self.pose_dim], outfit)  # the pose part of a motion decoder's input
        if self.normalized:
            x = (x - self.norm_mean) / self.norm_std
        x = torch.cat([x.transpose(0, 1), tile(cond, x.shape[1])], dim=-1)
        for level, blk in enumerate(self.blocks):
            x = self.graph.downsample(blk(x), level)
        return self.out_conv(x)[..., 0].transpose(0, 1)


def fc_kernels(model) -> list:
    """The generator's FC kernels (the encoder's mean and log-variance heads, the decoder's FC)
    of a :class:`CAPE` or :class:`MeshAutoencoder`: what the official code's L2 regulariser
    covers (``OptimConfig.fc_l2``; its condition networks' FCs lie outside its generator scope)."""
    return [model.encoder.fc_mu.weight, model.encoder.fc_logvar.weight, model.decoder.fc.weight]


class MeshAutoencoder(nn.Module):
    """The CoMA-style baseline: CAPE's encoder and decoder on the same hierarchy, without any
    condition, deterministic (z = the encoder's mean), trained with the reconstruction and edge
    losses only."""

    def __init__(self, hierarchy, cfg: CapeConfig | None = None):
        super().__init__()
        self.cfg = cfg or CapeConfig()
        self.graph = MeshGraph(hierarchy)
        self.encoder = Encoder(self.graph, self.cfg)
        self.decoder = Decoder(self.graph, self.cfg, conditioned=False)

    def forward(self, x, pose=None, outfit=None):
        mu, logvar = self.encoder(x)
        return self.decoder(mu), mu, torch.zeros_like(logvar)


class CAPE(nn.Module):
    """Conditional mesh VAE-GAN: encoder, decoder and patch discriminator sharing one graph."""

    def __init__(self, hierarchy, cfg: CapeConfig | None = None):
        super().__init__()
        self.cfg = cfg or CapeConfig()
        n_needed = max(len(self.cfg.enc_channels), len(self.cfg.dec_channels), len(self.cfg.disc_channels) + 1)
        if hierarchy.n_levels() < n_needed:
            raise ValueError(f"network needs {n_needed} mesh levels, hierarchy has {hierarchy.n_levels()}")
        self.graph = MeshGraph(hierarchy)
        self.encoder = Encoder(self.graph, self.cfg)
        self.decoder = Decoder(self.graph, self.cfg)
        self.discriminator = Discriminator(self.graph, self.cfg)
        # predicts the outfit from the code: trained to, while the encoder is trained to leave it
        # guessing (LossWeights.adv), so that the outfit label, not z, decides the garment type
        h = self.cfg.classifier_hidden
        self.latent_classifier = nn.Sequential(nn.Linear(self.cfg.nz, h), nn.LeakyReLU(self.cfg.leaky_slope),
                                               nn.Linear(h, self.cfg.n_outfits))

    def generator_parameters(self):
        return [p for n, p in self.named_parameters() if not n.startswith(("discriminator.", "latent_classifier."))]

    def forward(self, x, pose, outfit, sample: bool = True):
        """Auto-encode: returns (reconstruction (B, V, 3), mu (B, nz), logvar (B, nz))."""
        mu, logvar = self.encoder(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        return self.decoder(z, pose, outfit), mu, logvar
