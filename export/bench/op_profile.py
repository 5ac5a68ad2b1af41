"""Where a graph's time goes: onnxruntime's profiler, kernel time per op type."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from .sessions import _ort_session


#: Ops that only compute shapes (dynamic-shape bookkeeping), grouped in the op profile.
_SHAPE_OPS = ("Shape", "Gather", "Unsqueeze", "Squeeze", "Concat", "Slice", "Reshape", "ConstantOfShape", "Range",
              "Expand", "Cast", "Equal", "Where")


def profile_ops(path, feeds: dict, threads: int, runs: int = 10) -> dict:
    """Share of onnxruntime kernel time per op type over ``runs`` calls (its own profiler):
    where a denoiser step's time goes besides the GEMM-like Conv / MatMul / Gemm."""
    with tempfile.TemporaryDirectory() as tmp:
        sess = _ort_session(path, threads, profile_prefix=str(Path(tmp) / "prof"))
        cast = {i.name: np.ascontiguousarray(feeds[i.name], np.float32 if i.type == "tensor(float)" else np.int64)
                for i in sess.get_inputs()}
        sess.run(None, cast)  # warm-up, in the profile but dropped below by run count
        for _ in range(max(1, runs)):
            sess.run(None, cast)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + float(e["dur"])
    total = sum(per_op.values()) or 1.0
    out = {"runs": runs + 1, "kernel_ms_per_run": total / (runs + 1) / 1e3, "share": {}}
    shape_share = sum(v for k, v in per_op.items() if k in _SHAPE_OPS) / total
    for op, v in sorted(per_op.items(), key=lambda kv: -kv[1]):
        if op not in _SHAPE_OPS:
            out["share"][op] = v / total
    out["share"]["shape ops (" + "/".join(k for k in _SHAPE_OPS if k in per_op) + ")"] = shape_share
    out["gemm_like_share"] = sum(out["share"].get(k, 0.0) for k in ("Conv", "MatMul", "Gemm", "FusedConv",
                                                                      "FusedMatMul", "QLinearConv"))
    return out
