"""Floating-point work of an ONNX graph, counted from its shapes (no execution).

Matrix products (MatMul, Gemm) count 2·M·K·N per output matrix; everything else (element-wise
arithmetic, reductions, normalisation) is counted as one operation per output element and
reported apart, since it is memory-bound glue rather than GEMM work.
"""
from __future__ import annotations

import numpy as np


ELEMENTWISE = {"Add", "Sub", "Mul", "Div", "Relu", "LeakyRelu", "Sqrt", "Reciprocal", "Pow", "Neg", "Exp", "Tanh",
               "Sigmoid", "ReduceMean", "ReduceSum", "ReduceSumSquare", "InstanceNormalization", "BatchNormalization", "Max",
               "Min", "Clip", "Where"}


def _measured_shapes(model, batch: int) -> dict:
    """Every tensor's shape, from one onnxruntime run on zeros at ``batch`` (static shape
    inference loses the vertex count after the vertex-major reshapes, and counting those
    dimensions as the batch undercounts the work)."""
    import onnx
    import onnxruntime as ort

    m = onnx.ModelProto()
    m.CopyFrom(model)
    have = {o.name for o in m.graph.output}
    inits = {i.name for i in m.graph.initializer}
    names = []
    for node in m.graph.node:
        if node.op_type in ("MatMul", "Gemm") or node.op_type in ELEMENTWISE:
            for t in list(node.input) + list(node.output):
                if t and t not in inits and t not in have and t not in names:
                    names.append(t)
    for t in names:
        m.graph.output.append(onnx.helper.ValueInfoProto(name=t))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = {}
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else batch for d in i.shape]
        feeds[i.name] = np.zeros(shape, np.float32)
    outs = [o.name for o in sess.get_outputs()]
    return {n: list(v.shape) for n, v in zip(outs, sess.run(outs, feeds))}


def count_flops(path: str, batch: int = 1) -> dict:
    """{"gemm_flops", "other_flops", "by_op": {op: flops}} per forward pass at ``batch``."""
    import onnx

    model = onnx.load(path)
    g = model.graph
    shapes = _measured_shapes(model, batch)
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    for n in g.node:  # Constant nodes feeding products
        if n.op_type == "Constant":
            for at in n.attribute:
                if at.name == "value":
                    shapes[n.output[0]] = list(at.t.dims)
    by_op: dict[str, float] = {}
    gemm = other = 0.0
    for node in g.node:
        if node.op_type in ("MatMul", "Gemm"):
            a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
            out = shapes.get(node.output[0])
            if not a or not b or not out or None in a or None in b or None in out:
                raise ValueError(f"unknown shape at {node.name} ({node.op_type})")
            if node.op_type == "Gemm":
                trans_b = any(at.name == "transB" and at.i for at in node.attribute)
                K = b[1] if trans_b else b[0]
            else:
                K = a[-1]
            f = 2.0 * float(np.prod(out)) * K
            gemm += f
        elif node.op_type in ELEMENTWISE:
            out = shapes.get(node.output[0])
            f = float(np.prod(out)) if out and None not in out else 0.0
            other += f
        else:
            continue
        by_op[node.op_type] = by_op.get(node.op_type, 0.0) + f
    return {"gemm_flops": gemm, "other_flops": other, "by_op": by_op, "batch": batch}
