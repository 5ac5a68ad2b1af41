"""torch eager on the ONNX graph: the graph executed op by op with torch functions, same
weights (the comparison row). Imported only when that comparison runs; needs torch and onnx."""
from __future__ import annotations

import numpy as np

from .timing import _time_calls


def _torch_eager(path, feeds, threads, repeats, ref) -> dict:
    """Execute the ONNX graph op by op with torch functions (eager), same weights and inputs."""
    import onnx
    import torch

    torch.set_num_threads(int(threads))
    run = _torch_program(onnx.load(str(path)))
    tfeeds = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feeds.items()}
    with torch.inference_mode():
        out = run(tfeeds)[0].numpy()
        t = _time_calls(lambda: run(tfeeds), repeats)
    # the graph's shape arithmetic (Shape/Gather/Concat…) runs as torch ops too, one Python call each:
    # a fair account of eager execution of *this* graph, an upper bound on a hand-written module's
    t["max_abs_diff_vs_ort"] = float(np.max(np.abs(out - ref))) if ref is not None else None
    t["torch"] = torch.__version__
    t["ops"] = run.n_ops
    return t


def _torch_program(model):
    import torch
    import torch.nn.functional as F
    from onnx import numpy_helper

    g = model.graph
    consts = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in g.initializer}
    dt = {1: torch.float32, 10: torch.float16, 11: torch.float64, 7: torch.int64, 6: torch.int32, 9: torch.bool}

    def attrs(n):
        from onnx import helper

        return {a.name: helper.get_attribute_value(a) for a in n.attribute}

    def ints(t):
        return [int(v) for v in t.tolist()]

    def div(a, b):
        return torch.div(a, b, rounding_mode="trunc") if not a.is_floating_point() else a / b

    def slice_(x, starts, ends, axes=None, steps=None):
        starts, ends = ints(starts), ints(ends)
        axes = ints(axes) if axes is not None else list(range(len(starts)))
        steps = ints(steps) if steps is not None else [1] * len(starts)
        idx = [slice(None)] * x.dim()
        for s, e, a, st in zip(starts, ends, axes, steps):
            if st != 1:
                raise NotImplementedError("Slice with step ≠ 1")
            n = x.shape[a]
            s = max(0, min(n, s + n if s < 0 else s))
            e = max(0, min(n, e + n if e < 0 else e))
            idx[a] = slice(s, e)
        return x[tuple(idx)]

    def gather(x, i, axis=0):
        axis = axis % x.dim()
        i = torch.where(i < 0, i + x.shape[axis], i)
        out = torch.index_select(x, axis, i.reshape(-1))
        return out.reshape(tuple(x.shape[:axis]) + tuple(i.shape) + tuple(x.shape[axis + 1:]))

    def reshape(x, shape, allowzero=0):
        s = ints(shape)
        if not allowzero:
            s = [x.shape[k] if v == 0 else v for k, v in enumerate(s)]
        return x.reshape(s)

    def unsqueeze(x, axes):
        r = x.dim() + len(axes)
        for a in sorted(v % r for v in ints(axes)):
            x = x.unsqueeze(a)
        return x

    def conv(x, w, b=None, pads=None, strides=None, dilations=None, group=1, **_):
        nd = w.dim() - 2
        pads = list(pads or [0] * (2 * nd))
        fn = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}[nd]
        if pads[:nd] != pads[nd:]:
            x = F.pad(x, [p for k in reversed(range(nd)) for p in (pads[k], pads[k + nd])])
            pads = [0] * (2 * nd)
        return fn(x, w, b, stride=strides or 1, padding=pads[:nd], dilation=dilations or 1, groups=group)

    def gemm(a, b, c=None, alpha=1.0, beta=1.0, transA=0, transB=0):
        y = alpha * ((a.t() if transA else a) @ (b.t() if transB else b))
        return y + beta * c if c is not None else y

    def resize(x, roi=None, scales=None, sizes=None, mode="nearest", coordinate_transformation_mode="half_pixel",
               nearest_mode="round_prefer_floor", **_):
        mode = mode.decode() if isinstance(mode, bytes) else mode
        ctm = coordinate_transformation_mode
        ctm = ctm.decode() if isinstance(ctm, bytes) else ctm
        if mode != "nearest" or ctm != "asymmetric":
            raise NotImplementedError(f"Resize mode={mode} ctm={ctm}")
        if sizes is not None and sizes.numel():
            return F.interpolate(x, size=ints(sizes)[2:], mode="nearest")
        return F.interpolate(x, scale_factor=[float(v) for v in scales.tolist()[2:]], mode="nearest")

    ops = {
        "Add": lambda a, b: a + b, "Sub": lambda a, b: a - b, "Mul": lambda a, b: a * b, "Div": div,
        "Sqrt": torch.sqrt, "Sigmoid": torch.sigmoid, "Sin": torch.sin, "Cos": torch.cos, "Exp": torch.exp,
        "Tanh": torch.tanh, "Neg": torch.neg, "Erf": torch.erf, "Pow": torch.pow, "Equal": torch.eq,
        "Where": torch.where, "MatMul": torch.matmul, "Identity": lambda x: x,
        "Shape": lambda x: torch.tensor(list(x.shape), dtype=torch.int64),
        "Concat": lambda *xs, axis: torch.cat(xs, axis),
        "Gather": gather, "Reshape": reshape, "Unsqueeze": unsqueeze, "Slice": slice_,
        "Transpose": lambda x, perm: x.permute(*perm),
        "Cast": lambda x, to: x.to(dt[to]),
        "Softmax": lambda x, axis=-1: torch.softmax(x, axis),
        "Expand": lambda x, s: torch.broadcast_to(x, torch.broadcast_shapes(tuple(x.shape), tuple(ints(s)))),
        "ConstantOfShape": lambda s, value=None: torch.full(
            ints(s), float(numpy_helper.to_array(value).reshape(-1)[0]) if value is not None else 0.0,
            dtype=dt[value.data_type] if value is not None else torch.float32),
        "Conv": conv, "Gemm": gemm, "Resize": resize,
        "InstanceNormalization": lambda x, s, b, epsilon=1e-5: F.instance_norm(x, weight=s, bias=b, eps=epsilon),
        "LayerNormalization": lambda x, s, b=None, axis=-1, epsilon=1e-5: F.layer_norm(
            x, tuple(x.shape[axis % x.dim():]), s, b, epsilon),
    }
    program = []
    for n in g.node:
        a = attrs(n)
        if n.op_type == "Constant":
            consts[n.output[0]] = torch.from_numpy(numpy_helper.to_array(a["value"]).copy())
            continue
        if n.op_type not in ops:
            raise NotImplementedError(f"op {n.op_type}")
        program.append((ops[n.op_type], list(n.input), list(n.output), a))
    outputs = [o.name for o in g.output]

    def run(feeds):
        env = dict(consts)
        env.update(feeds)
        for fn, ins, outs, a in program:
            args = [env[i] if i else None for i in ins]
            while args and args[-1] is None:
                args.pop()
            r = fn(*args, **a)
            env[outs[0]] = r
        return [env[o] for o in outputs]

    run.n_ops = len(program)
    return run
