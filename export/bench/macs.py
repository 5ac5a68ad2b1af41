"""FLOPs of a graph: Conv / MatMul / Gemm multiply-accumulates at given input shapes (needs
the ``onnx`` package; callers treat its ImportError as "time only")."""
from __future__ import annotations

import numpy as np


def count_macs(path, feeds: dict) -> dict:
    """Conv / MatMul / Gemm multiply-accumulates of the graph at the shapes of ``feeds``.

    Shapes come from ONNX shape inference (with data propagation, on the graph with its
    inputs fixed to these shapes); any Conv/MatMul/Gemm whose shapes inference leaves
    unknown is reported in ``unresolved``."""
    import onnx
    from onnx import numpy_helper, shape_inference

    m = onnx.load(str(path))
    for i in m.graph.input:
        if i.name in feeds:
            dims = i.type.tensor_type.shape.dim
            for d, n in zip(dims, np.shape(feeds[i.name])):
                d.ClearField("dim_param")
                d.dim_value = int(n)
    m = shape_inference.infer_shapes(m, data_prop=True)
    shapes = {}
    for v in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        dims = v.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            shapes[v.name] = [int(d.dim_value) for d in dims]
    for init in m.graph.initializer:
        shapes[init.name] = list(init.dims)
    for n in m.graph.node:
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            shapes[n.output[0]] = list(numpy_helper.to_array(n.attribute[0].t).shape)
    macs = {"Conv": 0, "MatMul": 0, "Gemm": 0}
    wanted = [t for n in m.graph.node if n.op_type in macs for t in (n.input[0], n.input[1], n.output[0])]
    missing = sorted({t for t in wanted if t not in shapes})
    method = "onnx shape inference (data_prop)"
    if missing:  # Reshapes fed by Shape arithmetic defeat onnx's inference: read those shapes off one run
        shapes.update(_shapes_from_run(path, feeds, missing))
        method += f" + one onnxruntime run for {len(missing)} tensors it left unknown"
    unresolved = []
    for n in m.graph.node:
        if n.op_type not in macs:
            continue
        a, b, y = shapes.get(n.input[0]), shapes.get(n.input[1]), shapes.get(n.output[0])
        if a is None or b is None or y is None:
            unresolved.append(n.name or n.op_type)
            continue
        if n.op_type == "Conv":  # W [Cout, Cin/g, k...]: each output value takes Cin/g·Πk MACs
            macs["Conv"] += int(np.prod(y)) * int(np.prod(b[1:]))
        elif n.op_type == "MatMul":
            macs["MatMul"] += int(np.prod(y)) * int(a[-1])
        else:
            trans_a = next((at.i for at in n.attribute if at.name == "transA"), 0)
            macs["Gemm"] += int(np.prod(y)) * int(a[0] if trans_a else a[-1])
    return {"macs": macs, "total_macs": int(sum(macs.values())), "gflop": 2 * sum(macs.values()) / 1e9,
            "unresolved": unresolved, "shape_method": method}


def _shapes_from_run(path, feeds: dict, names: list[str]) -> dict:
    """Shapes of the tensors ``names`` from one onnxruntime run with them added as graph outputs
    (graph optimisation off, so every named tensor still exists)."""
    import onnx
    import onnxruntime as ort

    m = onnx.load(str(path))
    known = {o.name for o in m.graph.output}
    for t in names:
        if t not in known:
            m.graph.output.append(onnx.ValueInfoProto(name=t))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    s = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    types = {i.name: (np.int64 if "int64" in i.type else np.float32) for i in s.get_inputs()}
    outs = s.run(names, {k: np.asarray(feeds[k], types[k]) for k in types})
    return {k: list(np.shape(v)) for k, v in zip(names, outs)}
