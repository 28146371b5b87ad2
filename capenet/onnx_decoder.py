"""The CAPE decoder as a hand-built ONNX graph, laid out for onnxruntime's CPU kernels.

:func:`build_decoder` writes the same function as :class:`capenet.nn.model.Decoder` (same
inputs ``z``, ``pose``, ``outfit``, same output ``offsets`` (B, V, 3), the batch dynamic), built
node by node from the network's weights instead of traced from its PyTorch code. Measured
against the traced export (``capenet.export.export_decoder_traced``; docs/performance.md):

* **static shapes**: every vertex count and channel width is a constant of the graph; only the
  batch is free. No ``Shape``/``Gather``/``Concat`` arithmetic on shapes is left (the traced
  graph has ~900 such nodes of its 3,500), and every ``Reshape`` is a free view.
* **vertex-major rows**: features are kept as (V, B, C), so that a neighbour gather moves one
  contiguous row of B·C floats per index (a gather's cost is per index: in a batch-major layout
  it would pay B times as many), and every per-vertex linear layer is one ``Gemm`` on the
  (V·B, C) view (a residual or the other Chebyshev term added by an ``Add`` after it: Gemm's
  own ``C`` input is no faster for large tensors and twice as slow for small ones).
* **GroupNorm on the (V, B·C) view**, whose columns are the (example, channel) pairs: every
  column's mean and mean square over the vertices as products of a (1, V) row of 1/V with the
  view and with its square (parallel kernels); the groups combined on those (B, C) statistics
  by one product with a block-averaging matrix (law of total variance, as
  :class:`capenet.nn.graph.GroupNorm`); then one inference-mode BatchNormalization applies
  mean, variance and the affine map in one pass, and the ``Relu``. (Measured against
  ``GroupNormalization``-21, which onnxruntime 1.32 expands into ReduceMean/Sub/Div chains, a
  reshape around ``InstanceNormalization``, which needs a channels-first layout,
  ReduceSumSquare, which has no fast kernel over the vertex axis, and BatchNormalization in
  training mode for the statistics, which runs on one thread: docs/performance.md. The other
  variants stay selectable, :attr:`DecoderGraph.DEFAULTS`.)
* **neighbour gathers without padding**: every level's vertices are reordered by degree, so
  that the Laplacian's neighbour table splits into a few runs of rows of one width each
  (a gather of exactly the weighted slots, instead of every vertex padded to the largest
  degree: 12 slots at the coarsest level for a mean of 6); the output is put back in the body's
  vertex order at the end (3 channels). Indices are int32.
* **per-example constants are never tiled**: the condition's channels of the first GroupNorm,
  the condition's share of the first linear and of the skip layer, and every bias of a layer
  that feeds a GroupNorm or the skip path are carried as (B, C) offsets of the stored feature
  (a per-channel constant moves a GroupNorm's channel means and nothing else, passes through the
  barycentric up-sampling, whose weights sum to 1, and through linear layers as a bias), so
  they cost nothing per vertex.
* ``dec_output_scale`` is folded into the output layer's weights, a normalised network's
  per-vertex mean into its bias (the std is one ``Mul`` on 3 channels); a condition tiled into
  the output layer (``cond_into_output``) is a per-example constant of it, like the offsets.
"""
from __future__ import annotations

import numpy as np
import torch

OPSET = 18


def _np(t) -> np.ndarray:
    if isinstance(t, torch.Tensor):
        t = t.detach().cpu().numpy()
    a = np.asarray(t)
    return a.astype(np.float32) if a.dtype.kind == "f" else a


class _Builder:
    def __init__(self):
        from onnx import numpy_helper

        self._nh = numpy_helper
        self.nodes, self.inits, self._const = [], [], {}
        self._reshaped, self._views = {}, {}  # (source, shape) → view; view → source
        self.n = 0

    def const(self, arr, dtype=None) -> str:
        a = np.ascontiguousarray(np.asarray(arr, dtype=dtype) if dtype is not None else _np(arr))
        key = (a.dtype.str, a.shape, a.tobytes()) if a.size <= 16 else None
        if key is not None and key in self._const:
            return self._const[key]
        name = f"w{len(self.inits)}"
        self.inits.append(self._nh.from_array(a, name))
        if key is not None:
            self._const[key] = name
        return name

    def shape(self, *dims) -> str:
        return self.const(np.array(dims, np.int64))

    def op(self, op_type: str, inputs, n_out: int = 1, **attrs):
        from onnx import helper

        if op_type == "Reshape":  # one node per view of a tensor, views of views from the source
            src, shape = inputs
            src = self._views.get(src, src)
            key = (src, shape)
            if key not in self._reshaped:
                self._reshaped[key] = self.op("_Reshape", [src, shape])
                self._views[self._reshaped[key]] = src
            return self._reshaped[key]
        if op_type == "_Reshape":
            op_type = "Reshape"
        self.n += 1
        outs = [f"{op_type.lower()}{self.n}" + (f"_{i}" if n_out > 1 else "") for i in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=f"{op_type}_{self.n}", **attrs))
        return outs[0] if n_out == 1 else outs


class _Feat:
    """A per-vertex feature (V, B, C) in the graph, with an optional per-example offset: the
    true feature is ``name + offset`` (offset (B, C) or (1, C), or None)."""

    def __init__(self, name: str, V: int, C: int, offset: str | None = None):
        self.name, self.V, self.C, self.offset = name, V, C, offset


class DecoderGraph:
    """Builds the decoder's ONNX graph from a :class:`capenet.nn.model.Decoder`."""

    #: measured variants (docs/performance.md); the defaults are the fastest found
    DEFAULTS = {"stats": "matmul", "apply": "bn", "reorder": True, "classes": True, "index": "int32", "residual": "add",
                "weighted": "matmul"}

    def __init__(self, decoder, **opts):
        self.opts = {**self.DEFAULTS, **opts}
        if not decoder.conditioned:
            raise ValueError("the hand-built graph is for the conditioned CAPE decoder")
        self.dec, self.g = decoder, _Builder()
        graph = decoder.graph
        self.sizes = graph.sizes
        self._nbr = {l: (_np(getattr(graph, f"nbr_idx{l}")), _np(getattr(graph, f"nbr_w{l}"))) for l in range(graph.n_levels)}
        self._up = {l: (_np(getattr(graph, f"up_idx{l}")), _np(getattr(graph, f"up_w{l}"))) for l in range(graph.n_levels - 1)}
        n = len(self.sizes)
        # the order of each level's vertices inside the graph: perm[l][i] is the vertex at row i
        self.perm = {l: np.arange(self.sizes[l]) for l in range(n)}
        if self.opts["reorder"]:  # by degree, so that the Laplacian gathers in classes of one width
            for l in range(n):
                deg = (self._nbr[l][1] != 0).sum(1)
                self.perm[l] = np.argsort(deg, kind="stable")
            inv = {l: np.argsort(self.perm[l]) for l in range(n)}
            for l in range(n):
                idx, w = self._nbr[l]
                idx, w = inv[l][idx[self.perm[l]]], w[self.perm[l]]
                first = np.argsort(w == 0, axis=1, kind="stable")  # a row's weighted slots first
                self._nbr[l] = (np.take_along_axis(idx, first, 1), np.take_along_axis(w, first, 1))
            for l in range(n - 1):
                idx, w = self._up[l]
                self._up[l] = (inv[l + 1][idx[self.perm[l]]], w[self.perm[l]])

    # --- layout helpers -------------------------------------------------------------
    def flat(self, x: _Feat) -> str:
        """(V, B, C) → (V·B, C)"""
        return self.g.op("Reshape", [x.name, self.g.shape(-1, x.C)])

    def unflat(self, name: str, V: int, C: int, offset=None) -> _Feat:
        return _Feat(self.g.op("Reshape", [name, self.g.shape(V, -1, C)]), V, C, offset)

    def gemm(self, x: _Feat, W, C: str | None = None) -> str:
        """(V·B, C_out) = x (V·B, C_in) @ Wᵀ (+ C, a (V·B, C_out) tensor)."""
        ins = [self.flat(x), self.g.const(_np(W).T)]
        if C is not None and self.opts["residual"] == "gemm":
            return self.g.op("Gemm", ins + [C])
        y = self.g.op("Gemm", ins)
        # a separate Add: as fast as Gemm's C input for large tensors, 2× faster for small ones
        return y if C is None else self.g.op("Add", [y, C])

    def tiny_linear(self, a: str, W, b=None) -> str:
        """(B, C_in) @ Wᵀ + b for per-example vectors."""
        ins = [a, self.g.const(_np(W).T)] + ([self.g.const(_np(b))] if b is not None else [])
        return self.g.op("Gemm", ins)

    def weighted_gather(self, x: _Feat, idx: np.ndarray, w: np.ndarray) -> _Feat:
        """out[v] = Σ_k w[v, k] x[idx[v, k]]: one Gather of whole (B·C) rows, then the weighted
        sum over the K slots as one batched (V, 1, K) @ (V, K, B·C) product."""
        g = self.g
        Vout = idx.shape[0]
        rows = g.op("Reshape", [x.name, g.shape(x.V, -1)])
        s = self._weighted_sum(g.op("Gather", [rows, self._index(idx)], axis=0), w)
        return _Feat(g.op("Reshape", [s, g.shape(Vout, -1, x.C)]), Vout, x.C)

    def _weighted_sum(self, gathered: str, w: np.ndarray) -> str:
        """Σ_k w[v, k] · gathered[v, k, :] over the K slots: (V, K, B·C) → (V, B·C)."""
        g = self.g
        if self.opts["weighted"] == "einsum":
            return g.op("Einsum", [g.const(w.astype(np.float32)), gathered], equation="vk,vkc->vc")
        return g.op("MatMul", [g.const(w.astype(np.float32)[:, None, :]), gathered])  # (V, 1, B·C)

    def laplacian(self, x: _Feat, level: int) -> _Feat:
        idx, w = self._nbr[level]
        classes = self._classes(level) if self.opts["classes"] else [(0, len(idx), idx.shape[1])]
        if len(classes) == 1:
            return self.weighted_gather(x, idx[:, :classes[0][2]], w[:, :classes[0][2]])
        g = self.g
        rows = g.op("Reshape", [x.name, g.shape(x.V, -1)])
        parts = []
        for a, b, k in classes:  # rows a..b, k slots each: no padded slot gathered
            gat = g.op("Gather", [rows, self._index(idx[a:b, :k])], axis=0)
            parts.append(self._weighted_sum(gat, w[a:b, :k]))
        out = g.op("Concat", parts, axis=0)
        return _Feat(g.op("Reshape", [out, g.shape(x.V, -1, x.C)]), x.V, x.C)

    def _index(self, idx: np.ndarray) -> str:
        return self.g.const(idx.astype(np.int32 if self.opts["index"] == "int32" else np.int64))

    def _classes(self, level: int) -> list[tuple[int, int, int]]:
        """Rows of one Laplacian gather: (first row, end row, slots), the rows in order of
        degree (``reorder``), the degrees cut into runs that minimise the slots gathered plus a
        cost per run (a Concat pass, about one slot per vertex, and each run's nodes)."""
        if level in getattr(self, "_class_cache", {}):
            return self._class_cache[level]
        idx, w = self._nbr[level]
        deg = (w != 0).sum(1)
        V, K = len(deg), idx.shape[1]
        best = [(V * K, [(0, V, K)])]  # one gather over the padded table
        if self.opts["reorder"] and np.all(np.diff(deg) >= 0):
            vals, counts = np.unique(deg, return_counts=True)
            starts = np.concatenate([[0], np.cumsum(counts)])
            m = len(vals)
            # cost[j]: the cheapest cut of the first j degree values into runs
            cost, cut = [0.0] + [np.inf] * m, [0] * (m + 1)
            for j in range(1, m + 1):
                for i in range(j):
                    c = cost[i] + (starts[j] - starts[i]) * vals[j - 1] + 0.1 * V
                    if c < cost[j]:
                        cost[j], cut[j] = c, i
            runs, j = [], m
            while j > 0:
                i = cut[j]
                runs.append((int(starts[i]), int(starts[j]), int(max(vals[j - 1], 1))))
                j = i
            best.append((cost[m] + 1.0 * V, runs[::-1]))
        out = min(best, key=lambda t: t[0])[1]
        self._class_cache = {**getattr(self, "_class_cache", {}), level: out}
        return out

    # --- layers ---------------------------------------------------------------------
    def _ones_b(self) -> str:
        """(B, 1) ones, for tiling per-channel vectors over the batch."""
        if getattr(self, "_ones", None) is None:
            g = self.g
            z0 = g.op("Slice", ["z", g.const(np.array([0], np.int64)), g.const(np.array([1], np.int64)), g.const(np.array([1], np.int64))])
            self._ones = g.op("Add", [g.op("Mul", [z0, g.const(np.float32(0.0))]), g.const(np.float32(1.0))])
        return self._ones

    def _per_column(self, v) -> str:
        """A per-channel vector (C,) as the (B·C,) vector of the (V, B·C) view's columns."""
        g = self.g
        t = g.op("Mul", [self._ones_b(), g.const(_np(v)[None])]) if not isinstance(v, str) else v
        return g.op("Reshape", [t, g.shape(-1)])

    def _channel_stats(self, x: _Feat):
        """Per (example, channel) mean and (population) variance over the vertices, (B, C) each."""
        g = self.g
        if self.opts["stats"] == "bn":  # BatchNormalization in training mode on the (V, B·C) view
            rows = g.op("Reshape", [x.name, g.shape(x.V, -1)])
            one, zero = self._per_column(np.ones(x.C, np.float32)), self._per_column(np.zeros(x.C, np.float32))
            _, m, var = g.op("BatchNormalization", [rows, one, zero, zero, one], n_out=3, training_mode=1, momentum=0.0)
            return g.op("Reshape", [m, g.shape(-1, x.C)]), g.op("Reshape", [var, g.shape(-1, x.C)])
        if self.opts["stats"] == "matmul":  # sums as (1, V) @ (V, B·C) products
            rows = g.op("Reshape", [x.name, g.shape(x.V, -1)])
            avg = g.const(np.full((1, x.V), 1.0 / x.V, np.float32))
            m = g.op("MatMul", [avg, rows])
            e2 = g.op("MatMul", [avg, g.op("Mul", [rows, rows])])
            m, e2 = g.op("Reshape", [m, g.shape(-1, x.C)]), g.op("Reshape", [e2, g.shape(-1, x.C)])
        else:  # ReduceSum and ReduceSumSquare over the vertices
            ax0 = g.const(np.array([0], np.int64))
            m = g.op("Mul", [g.op("ReduceSum", [x.name, ax0], keepdims=0), g.const(np.float32(1.0 / x.V))])
            e2 = g.op("Mul", [g.op("ReduceSumSquare", [x.name, ax0], keepdims=0), g.const(np.float32(1.0 / x.V))])
        return m, g.op("Sub", [e2, g.op("Mul", [m, m])])

    def norm_relu(self, x: _Feat, norm, const: str | None = None):
        """relu(GroupNorm(x [, const])) → (the normalised, rectified x (V, B, C) as a tensor name,
        the normalised const (B, C_c) before the ReLU or None)."""
        g = self.g
        V, C = x.V, x.C
        Cc = norm.channels - C
        G = norm.groups
        Cg = norm.channels // G
        rows = g.op("Reshape", [x.name, g.shape(V, -1)])
        if self.opts["apply"] == "bn" and Cg == 1 and const is None and self.opts["stats"] == "bn":
            # one group per channel: BatchNormalization in training mode on the (V, B·C) view is
            # the GroupNorm (a per-channel offset cancels)
            one = self._per_column(np.ones(C, np.float32))
            y, _, _ = g.op("BatchNormalization", [rows, self._per_column(norm.weight), self._per_column(norm.bias), one, one],
                           n_out=3, training_mode=1, momentum=0.0, epsilon=float(norm.eps))
            return g.op("Relu", [g.op("Reshape", [y, g.shape(V, -1, C)])]), None
        m, var = self._channel_stats(x)
        mean = g.op("Add", [m, x.offset]) if x.offset is not None else m
        if const is not None:
            mean = g.op("Concat", [mean, const], axis=1)
            var = g.op("Concat", [var, g.op("Mul", [const, g.const(np.float32(0.0))])], axis=1)
        P = np.kron(np.eye(G, dtype=np.float32), np.full((Cg, Cg), 1.0 / Cg, np.float32))  # group average
        Pc = g.const(P)
        mg = g.op("MatMul", [mean, Pc])  # each channel's group mean
        d = g.op("Sub", [mean, mg])
        varg = g.op("MatMul", [g.op("Add", [var, g.op("Mul", [d, d])]), Pc])  # total variance of the group
        cn = None
        if self.opts["apply"] == "bn":
            if const is not None:
                split = g.const(np.array([C, Cc], np.int64))
                mg, mg_c = g.op("Split", [mg, split], n_out=2, axis=1)
                varg, varg_c = g.op("Split", [varg, split], n_out=2, axis=1)
                inv_c = g.op("Reciprocal", [g.op("Sqrt", [g.op("Add", [varg_c, g.const(np.float32(norm.eps))])])])
                cn = g.op("Add", [g.op("Mul", [g.op("Mul", [g.op("Sub", [const, mg_c]), inv_c]), g.const(_np(norm.weight)[C:])]),
                                  g.const(_np(norm.bias)[C:])])
            if x.offset is not None:
                mg = g.op("Sub", [mg, x.offset])  # in terms of the stored feature
            y = g.op("BatchNormalization", [rows, self._per_column(_np(norm.weight)[:C]), self._per_column(_np(norm.bias)[:C]),
                                            self._per_column(mg), self._per_column(varg)], epsilon=float(norm.eps))
            return g.op("Relu", [g.op("Reshape", [y, g.shape(V, -1, C)])]), cn
        inv = g.op("Reciprocal", [g.op("Sqrt", [g.op("Add", [varg, g.const(np.float32(norm.eps))])])])
        scale = g.op("Mul", [inv, g.const(_np(norm.weight))])
        shift = g.op("Sub", [g.const(_np(norm.bias)), g.op("Mul", [mg, scale])])
        if const is not None:
            split = g.const(np.array([C, Cc], np.int64))
            scale, scale_c = g.op("Split", [scale, split], n_out=2, axis=1)
            shift, shift_c = g.op("Split", [shift, split], n_out=2, axis=1)
            cn = g.op("Add", [g.op("Mul", [const, scale_c]), shift_c])
        if x.offset is not None:  # the stored feature lacks the offset: fold it into the shift
            shift = g.op("Add", [shift, g.op("Mul", [x.offset, scale])])
        y = g.op("Relu", [g.op("Add", [g.op("Mul", [x.name, scale]), shift])])
        return y, cn

    def cheb_input_side(self, h: _Feat, conv) -> _Feat:
        """Σ_k T_k(L̃) h W_kᵀ, the bias carried as the offset. h has no offset."""
        g, K, ci = self.g, conv.K, conv.c_in
        W = _np(conv.lin.weight)
        terms = [h]
        if K > 1:
            terms.append(self.laplacian(h, conv.level))
        for _ in range(2, K):
            lt = self.laplacian(terms[-1], conv.level)
            t = g.op("Sub", [g.op("Mul", [lt.name, g.const(np.float32(2.0))]), terms[-2].name])
            terms.append(_Feat(t, h.V, ci))
        acc = None
        for k, t in enumerate(terms):
            acc = self.gemm(t, W[:, k * ci:(k + 1) * ci], acc)
        bias = g.const(_np(conv.lin.bias)[None]) if conv.lin.bias is not None else None
        return self.unflat(acc, h.V, conv.c_out, bias)

    def block(self, x: _Feat, blk, cond: str) -> _Feat:
        g = self.g
        if blk.upsample_from is not None:
            idx, w = self._up[blk.level]
            if not np.allclose(w.sum(1), 1.0, atol=1e-5):
                raise ValueError("up-sampling weights do not sum to 1: the offset cannot pass through")
            off = x.offset
            x = self.weighted_gather(x, idx, w)
            x.offset = off
        i = blk.c_in
        h1, cn = self.norm_relu(x, blk.norm1, cond)
        W1, Ws = _np(blk.lin1.weight), _np(blk.skip.weight)
        y1 = self.unflat(self.gemm(_Feat(h1, x.V, i), W1[:, :i]), x.V, W1.shape[0],
                         self.tiny_linear(g.op("Relu", [cn]), W1[:, i:], _np(blk.lin1.bias)))
        skip = self.gemm(x, Ws[:, :i])  # (V·B, C_out), stored part
        skip_off = self.tiny_linear(cond, Ws[:, i:], _np(blk.skip.bias))
        if x.offset is not None:
            skip_off = g.op("Add", [skip_off, self.tiny_linear(x.offset, Ws[:, :i])])
        h2, _ = self.norm_relu(y1, blk.norm2)
        y2 = self.cheb_input_side(_Feat(h2, x.V, y1.C), blk.conv)
        h3, _ = self.norm_relu(y2, blk.norm3)
        out = self.gemm(_Feat(h3, x.V, y2.C), _np(blk.lin2.weight), skip)
        off = g.op("Add", [skip_off, g.const(_np(blk.lin2.bias)[None])])
        return self.unflat(out, x.V, blk.lin2.out_features, off)

    def output(self, x: _Feat, cond: str) -> str:
        """The output Chebyshev layer (output side: products first, recurrence on its few
        channels), the per-vertex bias, the output scale and, for a normalised network, the
        training statistics (``y · std + mean``), → (V, B, 3) name. With ``cond_into_output``
        the layer's last input channels are the (B, C) condition ``cond``, added per example."""
        g, dec = self.g, self.dec
        conv = dec.out_conv
        K, ci, co = conv.K, conv.c_in, conv.c_out
        cx = x.C  # the feature's channels; the others the condition's
        s = float(dec.output_scale)
        W = _np(conv.lin.weight) * s
        Wk = [W[:, k * ci:k * ci + cx] for k in range(K)]
        Wc = [W[:, k * ci + cx:(k + 1) * ci] for k in range(K)] if ci > cx else None

        def term(k, C=None):  # x W_kᵀ as (V, B, co), the offset's and condition's shares added (few channels)
            y = self.unflat(self.gemm(x, Wk[k], C), x.V, co)
            for const, Wt in ((x.offset, Wk[k]), (cond if Wc else None, Wc[k] if Wc else None)):
                if const is not None:
                    y = _Feat(g.op("Add", [y.name, self.tiny_linear(const, Wt)]), x.V, co)
            return y

        lap = lambda t: self.laplacian(t, 0)  # noqa: E731
        if K == 1:
            y = term(0)
        else:  # Clenshaw: b_k = y_k + 2 L̃ b_{k+1} − b_{k+2}; out = y_0 + L̃ b_1 − b_2
            b1, b2 = term(K - 1), None
            for k in range(K - 2, 0, -1):
                t = g.op("Add", [term(k).name, g.op("Mul", [lap(b1).name, g.const(np.float32(2.0))])])
                if b2 is not None:
                    t = g.op("Sub", [t, b2.name])
                b1, b2 = _Feat(t, x.V, co), b1
            lb = lap(b1)
            y = term(0, g.op("Reshape", [lb.name, g.shape(-1, co)]))
            if b2 is not None:
                y = _Feat(g.op("Sub", [y.name, b2.name]), x.V, co)
        bias = _np(dec.out_bias)[self.perm[0]] * s
        if conv.lin.bias is not None:
            bias = bias + _np(conv.lin.bias) * s
        out = y.name
        if dec.normalized:  # (y + b) · std + mean = y · std + (b · std + mean)
            std, mean = _np(dec.norm_std)[self.perm[0]], _np(dec.norm_mean)[self.perm[0]]
            out = g.op("Mul", [out, g.const(std[:, None, :])])
            bias = bias * std + mean
        return g.op("Add", [out, g.const(bias[:, None, :])])

    def build(self):
        """The ONNX model (``onnx.ModelProto``)."""
        from onnx import TensorProto, helper

        g, dec, cfg = self.g, self.dec, self.dec.cfg
        B = "batch"
        inputs = [helper.make_tensor_value_info("z", TensorProto.FLOAT, [B, cfg.nz]),
                  helper.make_tensor_value_info("pose", TensorProto.FLOAT, [B, cfg.pose_dim]),
                  helper.make_tensor_value_info("outfit", TensorProto.FLOAT, [B, cfg.n_outfits])]
        if dec.dynamic is not None:
            inputs += [helper.make_tensor_value_info("motion", TensorProto.FLOAT, [B, cfg.motion_size]),
                       helper.make_tensor_value_info("dynamics", TensorProto.FLOAT, [B, 1])]
        pm = dec.cond.pose
        p = self.tiny_linear("pose", pm[0].weight, pm[0].bias)
        p = g.op("LeakyRelu", [p], alpha=float(pm[1].negative_slope))
        p = self.tiny_linear(p, pm[2].weight, pm[2].bias)
        o = self.tiny_linear("outfit", dec.cond.outfit.weight, dec.cond.outfit.bias)
        cond = g.op("Concat", [p, o], axis=1)
        V3, F = self.sizes[dec.top], cfg.dec_fc
        p3 = self.perm[dec.top]  # the FC's outputs in the graph's vertex order
        Wfc = _np(dec.fc.weight).reshape(V3, F, -1)[p3].reshape(V3 * F, -1)
        bfc = _np(dec.fc.bias).reshape(V3, F)[p3].reshape(-1)
        h = self.tiny_linear(g.op("Concat", ["z", cond], axis=1), Wfc, bfc)
        if dec.fc_act is not None:
            h = g.op("LeakyRelu", [h], alpha=float(dec.fc_act.negative_slope))
        x = g.op("Transpose", [g.op("Reshape", [h, g.shape(-1, V3, F)])], perm=[1, 0, 2])  # (V3, B, F)
        x = _Feat(x, V3, F)
        x = self.unflat(self.gemm(x, dec.conv1x1.weight), V3, dec.conv1x1.out_features, g.const(_np(dec.conv1x1.bias)[None]))
        for blk in dec.blocks:
            x = self.block(x, blk, cond)
        y = self.output(x, cond)  # (V, B, 3), the graph's vertex order
        if not np.array_equal(self.perm[0], np.arange(self.sizes[0])):  # back to the body's order
            rows = g.op("Reshape", [y, g.shape(self.sizes[0], -1)])
            y = g.op("Reshape", [g.op("Gather", [rows, self._index(np.argsort(self.perm[0]))], axis=0), g.shape(self.sizes[0], -1, 3)])
        y = g.op("Transpose", [y], perm=[1, 0, 2])
        if dec.dynamic is not None:  # + dynamics · (MLP coefficients · basis), DynamicHead
            mlp = dec.dynamic.mlp
            a = g.op("Concat", ["z", "pose", "motion", "outfit"], axis=1)
            a = g.op("LeakyRelu", [self.tiny_linear(a, mlp[0].weight, mlp[0].bias)], alpha=float(mlp[1].negative_slope))
            a = g.op("LeakyRelu", [self.tiny_linear(a, mlp[2].weight, mlp[2].bias)], alpha=float(mlp[3].negative_slope))
            a = g.op("Mul", [self.tiny_linear(a, mlp[4].weight, mlp[4].bias), "dynamics"])
            d = g.op("MatMul", [a, g.const(0.01 * _np(dec.dynamic.basis))])  # (B, V·3)
            y = g.op("Add", [y, g.op("Reshape", [d, g.shape(-1, self.sizes[0], 3)])])
        if dec.masked:
            m = g.op("MatMul", ["outfit", g.const(_np(dec.out_mask))])  # (B, V)
            y = g.op("Mul", [y, g.op("Unsqueeze", [m, g.const(np.array([2], np.int64))])])
        g.nodes.append(helper.make_node("Identity", [y], ["offsets"], name="offsets"))
        out = [helper.make_tensor_value_info("offsets", TensorProto.FLOAT, [B, self.sizes[0], 3])]
        used = {i for n in g.nodes for i in n.input}
        graph = helper.make_graph(g.nodes, "cape_decoder", inputs, out, initializer=[t for t in g.inits if t.name in used])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="capenet.onnx_decoder")
        model.ir_version = 8
        return model


def build_decoder(decoder, **opts):
    """The hand-built ONNX model of a conditioned :class:`capenet.nn.model.Decoder`."""
    with torch.no_grad():
        return DecoderGraph(decoder.eval(), **opts).build()


def export_decoder_fast(model, path: str, **opts) -> None:
    """Write ``decoder.onnx`` of a CAPE model from the hand-built graph (checked by onnx)."""
    import onnx

    m = build_decoder(model.decoder, **opts)
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, path)


def parity_inputs(cfg, B: int, seed: int = 0):
    """Decoder inputs that exercise every path: codes of a wide spread, random rotations for
    every conditioning joint, every outfit in turn. numpy float32 (z, pose, outfit)."""
    g = torch.Generator().manual_seed(seed)
    z = 1.5 * torch.randn(B, cfg.nz, generator=g)
    q, r = torch.linalg.qr(torch.randn(B * cfg.pose_dim // 9, 3, 3, generator=g))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    pose = q.reshape(B, cfg.pose_dim)
    outfit = torch.eye(cfg.n_outfits)[torch.arange(B) % cfg.n_outfits]
    out = (z.numpy(), pose.numpy().astype(np.float32), outfit.numpy())
    if cfg.motion_size:  # a motion window of a wide spread, and dynamics amounts from 0 to 2
        motion = 0.3 * torch.randn(B, cfg.motion_size, generator=g)
        out += (motion.numpy(), np.linspace(0.0, 2.0, B, dtype=np.float32).reshape(B, 1))
    return out


def max_deviation_mm(decoder, onnx_file: str, batches=(1, 5), seed: int = 0, threads: int = 0) -> float:
    """The largest distance (mm) of a vertex of ``onnx_file``'s offsets, run in onnxruntime,
    from the PyTorch ``decoder``'s, over a few inputs (:func:`parity_inputs`) at each batch size."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    sess = ort.InferenceSession(onnx_file, so, providers=["CPUExecutionProvider"])
    worst = 0.0
    decoder = decoder.eval()
    for i, B in enumerate(batches):
        z, pose, outfit, *motion = parity_inputs(decoder.cfg, B, seed + i)
        cond = np.concatenate([pose, *motion], axis=1)
        with torch.no_grad():
            ref = decoder(torch.from_numpy(z), torch.from_numpy(cond), torch.from_numpy(outfit)).numpy()
        feeds = {"z": z, "pose": pose, "outfit": outfit}
        if motion:
            feeds.update(motion=motion[0], dynamics=motion[1])
        got = sess.run(["offsets"], feeds)[0]
        if got.shape != ref.shape or not np.isfinite(got).all():
            return float("inf")
        worst = max(worst, float(np.linalg.norm(got - ref, axis=-1).max() * 1000.0))
    return worst
