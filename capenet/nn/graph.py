"""Graph operators of a mesh hierarchy (torch), fast to train and clean to export to ONNX.

Inside the network tensors are **vertex-major**: ``(V, B, C)`` for V vertices of one level,
B examples and C features, so that one vertex's features for the whole batch are one contiguous
row of B·C floats. Every operator is a fixed-size gather, no sparse tensors:

* the rescaled Laplacian ``L̃ = L − I = −D^{-1/2} A D^{-1/2}`` of each level is a padded
  neighbour list (an index and a weight per slot; padded slots weigh 0);
* up-sampling is a 3-neighbour barycentric gather; down-sampling selects rows.

Training runs them as ``embedding_bag`` (gather, weight and sum fused in one kernel, about 25×
faster on CPU than separate ops); :func:`export_mode` switches to Gather and a batched MatMul
over the slots, which export to ONNX as such. Both compute the same sums (tested).
"""
from __future__ import annotations

import contextlib

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class MeshGraph(nn.Module):
    """Buffers of every level of a :class:`capenet.mesh.MeshHierarchy`.

    Level 0 is the full mesh; level l+1 keeps a subset of level l's vertices.
    """

    def __init__(self, hierarchy):
        super().__init__()
        self.sizes = list(hierarchy.sizes())
        self.n_levels = len(self.sizes)
        self.export = False
        for l in range(self.n_levels):
            idx, w = hierarchy.neighbours(l)
            self.register_buffer(f"nbr_idx{l}", torch.as_tensor(np.asarray(idx), dtype=torch.long))
            self.register_buffer(f"nbr_w{l}", torch.as_tensor(np.asarray(w), dtype=torch.float32))
        for l in range(self.n_levels - 1):
            self.register_buffer(f"down{l}", torch.as_tensor(np.asarray(hierarchy.down[l]), dtype=torch.long))
            self.register_buffer(f"up_idx{l}", torch.as_tensor(np.asarray(hierarchy.up_index[l]), dtype=torch.long))
            self.register_buffer(f"up_w{l}", torch.as_tensor(np.asarray(hierarchy.up_weight[l]), dtype=torch.float32))

    def _weighted_gather(self, x: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """out[v] = Σ_k w[v, k] · x[idx[v, k]]. x: (Vin, B, C), idx/w: (Vout, K) → (Vout, B, C)."""
        Vin, B, C = x.shape
        if self.export:
            # Gather, then the weighted sum over the K slots as one batched product
            # (V, 1, K) @ (V, K, B·C): onnxruntime runs this about 2× faster than Mul + ReduceSum
            g = x.reshape(Vin, B * C).index_select(0, idx.reshape(-1)).reshape(idx.shape[0], idx.shape[1], B * C)
            return torch.matmul(w.to(x.dtype)[:, None, :], g).reshape(idx.shape[0], B, C)
        out = F.embedding_bag(idx, x.reshape(Vin, B * C), mode="sum", per_sample_weights=w.to(x.dtype))
        return out.reshape(idx.shape[0], B, C)

    def laplacian(self, x: torch.Tensor, level: int) -> torch.Tensor:
        """L̃ x on one level. x: (V_l, B, C) → (V_l, B, C)."""
        return self._weighted_gather(x, getattr(self, f"nbr_idx{level}"), getattr(self, f"nbr_w{level}"))

    def downsample(self, x: torch.Tensor, level: int) -> torch.Tensor:
        """(V_l, B, C) → (V_{l+1}, B, C): keep the coarse level's vertices."""
        return x.index_select(0, getattr(self, f"down{level}"))

    def upsample(self, x: torch.Tensor, level: int) -> torch.Tensor:
        """(V_{l+1}, B, C) → (V_l, B, C): barycentric interpolation on the coarse triangles."""
        return self._weighted_gather(x, getattr(self, f"up_idx{level}"), getattr(self, f"up_w{level}"))


@contextlib.contextmanager
def export_mode(module: nn.Module):
    """Within the block, every :class:`MeshGraph` in ``module`` uses ONNX-exportable gathers."""
    graphs = [m for m in module.modules() if isinstance(m, MeshGraph)]
    old = [g.export for g in graphs]
    for g in graphs:
        g.export = True
    try:
        yield module
    finally:
        for g, o in zip(graphs, old):
            g.export = o


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """A per-vertex linear layer on (..., C_in) as one 2-D product: exports as a Gemm with the
    bias fused (a 3-D MatMul + Add otherwise)."""
    y = F.linear(x.reshape(-1, x.shape[-1]), weight, bias)
    return y.reshape(x.shape[:-1] + (weight.shape[0],))


class VertexLinear(nn.Linear):
    """``nn.Linear`` applied through :func:`linear` (same parameters and state-dict keys)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self.weight, self.bias)


def group_count(channels: int, max_groups: int = 32) -> int:
    """min(32, C) groups when that divides C, else the largest divisor of C below it."""
    for g in range(min(max_groups, channels), 0, -1):
        if channels % g == 0:
            return g
    return 1


class GroupNorm(nn.Module):
    """Group normalisation of vertex-major ``(V, B, C)`` features: statistics per example and
    group over all vertices and the group's channels, then a per-channel affine map
    (``torch.nn.GroupNorm`` semantics, min(32, C) groups).

    Statistics are built from per-channel mean and variance over the vertices (one stable pass,
    ``var_mean``), combined per group with the law of total variance. That lets some channels be
    *node-constant* (the same value on every vertex, like CAPE's tiled condition): pass them as
    ``const`` (B, C_c) instead of tiling them; they take the last C_c channels of the layer. Their
    normalised values are node-constant too and come back as (B, C_c), so a following linear
    layer turns them into a per-example bias: the exact algebra of normalising the concatenation
    without ever building it.
    """

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.channels = channels
        self.groups = group_count(channels)
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor, const: torch.Tensor | None = None):
        """x: (V, B, C_x); const: optional (B, C_c) with C_x + C_c = channels.
        Returns the normalised x (V, B, C_x), and the normalised const (B, C_c) if given."""
        V, B, Cx = x.shape
        G, Cg = self.groups, self.channels // self.groups
        var_x, mean_x = torch.var_mean(x, dim=0, unbiased=False)  # (B, C_x) each
        if const is not None:
            mean_c = torch.cat([mean_x, const], dim=1)
            var_c = torch.cat([var_x, torch.zeros_like(const)], dim=1)
        else:
            mean_c, var_c = mean_x, var_x
        mean_c, var_c = mean_c.reshape(B, G, Cg), var_c.reshape(B, G, Cg)
        mean_g = mean_c.mean(-1, keepdim=True)
        var_g = (var_c + (mean_c - mean_g).pow(2)).mean(-1, keepdim=True)  # total variance
        # per (example, channel); parameters are used unreshaped (the TorchScript exporter
        # misorders constant-folded reshapes of parameters)
        scale = torch.rsqrt(var_g + self.eps).expand(B, G, Cg).reshape(B, self.channels) * self.weight
        shift = self.bias - mean_g.expand(B, G, Cg).reshape(B, self.channels) * scale
        y = torch.addcmul(shift[:, :Cx], x, scale[:, :Cx])  # one pass over the big tensor
        if const is None:
            return y
        return y, const * scale[:, Cx:] + shift[:, Cx:]


class ChebConv(nn.Module):
    """Chebyshev graph convolution with K polynomial terms T0..T(K−1) of L̃ (K=1: per-vertex linear).

    ``y = Σ_k T_k(L̃) x W_k + b`` on ``(V, B, C)``. The recurrence runs on whichever side has
    fewer channels: on the input (``T_k x``, then one matrix product) when C_in ≤ C_out,
    otherwise on the output (one product to K·C_out channels, then Clenshaw's recurrence), so
    the gathers touch min(C_in, C_out) channels.
    """

    def __init__(self, graph: MeshGraph, level: int, c_in: int, c_out: int, K: int, bias: bool = True):
        super().__init__()
        self.graph, self.level, self.K = graph, level, K
        self.c_in, self.c_out = c_in, c_out
        self.lin = VertexLinear(K * c_in, c_out, bias=bias)
        self.input_side = c_in <= c_out

    def forward(self, x: torch.Tensor, const: torch.Tensor | None = None) -> torch.Tensor:
        """x (V, B, C_in) → (V, B, C_out). ``const`` (B, C_c), optional: per-example channels
        the same on every vertex, the input's last C_c of C_in channels (a tiled condition),
        given once instead of tiled."""
        lap = lambda t: self.graph.laplacian(t, self.level)  # noqa: E731
        if const is not None and (self.input_side or self.K == 1):
            x, const = torch.cat([x, const[None].expand(x.shape[0], -1, -1)], dim=-1), None
        if self.K == 1:
            return self.lin(x)
        if self.input_side:
            terms = [x, lap(x)]
            for _ in range(2, self.K):
                terms.append(2.0 * lap(terms[-1]) - terms[-2])
            return self.lin(torch.cat(terms, dim=-1))
        # output side: y_k = x W_k for every k, then Σ_k T_k(L̃) y_k by Clenshaw
        W = self.lin.weight.reshape(self.c_out, self.K, self.c_in).transpose(0, 1).reshape(self.K * self.c_out, self.c_in)
        if const is None:
            ys = linear(x, W)
        else:
            cx = self.c_in - const.shape[-1]
            ys = linear(x, W[:, :cx]) + torch.nn.functional.linear(const, W[:, cx:])[None]
        ys = ys.split(self.c_out, dim=-1)
        b1 = ys[-1]
        b2 = None
        for k in range(self.K - 2, 0, -1):
            b1, b2 = ys[k] + 2.0 * lap(b1) - (b2 if b2 is not None else 0.0), b1
        y = ys[0] + lap(b1)
        if b2 is not None:
            y = y - b2
        return y + self.lin.bias if self.lin.bias is not None else y
