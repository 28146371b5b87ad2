"""Floating-point work of an ONNX graph, counted from its shapes (no execution).

Matrix products (MatMul, Gemm) count 2·M·K·N per output matrix; everything else (element-wise
arithmetic, reductions, normalisation) is counted as one operation per output element and
reported apart, since it is memory-bound glue rather than GEMM work.
"""
from __future__ import annotations

import numpy as np


def _fixed_batch(model, batch: int):
    import onnx

    m = onnx.ModelProto()
    m.CopyFrom(model)
    for vi in list(m.graph.input) + list(m.graph.output):
        for d in vi.type.tensor_type.shape.dim:
            if d.dim_param:
                d.dim_value = batch
    return m


ELEMENTWISE = {"Add", "Sub", "Mul", "Div", "Relu", "LeakyRelu", "Sqrt", "Reciprocal", "Pow", "Neg", "Exp", "Tanh",
               "Sigmoid", "ReduceMean", "ReduceSum", "InstanceNormalization", "Max", "Min", "Clip", "Where"}


def count_flops(path: str, batch: int = 1) -> dict:
    """{"gemm_flops", "other_flops", "by_op": {op: flops}} per forward pass at ``batch``."""
    import onnx
    from onnx import shape_inference

    model = shape_inference.infer_shapes(_fixed_batch(onnx.load(path), batch), data_prop=True)
    g = model.graph
    shapes = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        # the batch is the only free dimension; shape inference sometimes loses its name
        # after a Reshape ('unk__N'), so every symbolic dimension counts as the batch
        dims = [d.dim_value if d.HasField("dim_value") else batch for d in vi.type.tensor_type.shape.dim]
        shapes[vi.name] = dims
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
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
