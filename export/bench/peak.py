"""This machine's measured GEMM peaks: fp32 (numpy, onnxruntime) and bf16 (OpenVINO)."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from .timing import _time_calls


def _matmul_model(n: int):
    """An ONNX graph of one fp32 ``C = A @ B`` with A, B ``[n, n]`` (ImportError without onnx)."""
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm",
                          [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n]),
                           helper.make_tensor_value_info("B", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def gemm_peak(n: int, threads: int, repeats: int = 5) -> dict:
    """Measured fp32 GEMM throughput of an n×n×n matmul: numpy (its BLAS) and onnxruntime."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    flop = 2.0 * n ** 3
    t_np = _time_calls(lambda: a @ b, repeats)
    out = {"n": n, "numpy_gflops": flop / t_np["min_s"] / 1e9}
    try:
        model = _matmul_model(n)
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        t = _time_calls(lambda: s.run(None, {"A": a, "B": b}), repeats)
        out["ort_gflops"] = flop / t["min_s"] / 1e9
    except ImportError:
        out["ort_gflops"] = None
    out["peak_gflops"] = max(v for v in (out["numpy_gflops"], out["ort_gflops"]) if v)
    # bf16 keeps climbing past n (measured: 2048³ ≈ 250, 4096³ ≈ 460 GFLOP/s here): best of n and 2n
    big = rng.standard_normal((2 * n, 2 * n)).astype(np.float32)
    bf16 = [_bf16_gemm_peak(x, x, threads, repeats) for x in (a, big)]
    out["bf16_gflops"] = max(bf16) if all(v is not None for v in bf16) else None
    out["bf16_n"] = 2 * n if out["bf16_gflops"] is not None and bf16[1] >= bf16[0] else n
    return out


def _bf16_gemm_peak(a: np.ndarray, b: np.ndarray, threads: int, repeats: int) -> float | None:
    """bf16 GEMM throughput of ``a @ b`` (square) on OpenVINO (bf16 compute hint), where the CPU
    has bf16 (AVX512-BF16 / AMX): the peak an OpenVINO bf16 step is held against. None if
    OpenVINO or bf16 is missing."""
    try:
        import onnx
        import openvino as ov
    except ImportError:
        return None
    if "BF16" not in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        return None
    from diffren.runtime.models.openvino_engine import OpenVINOSession

    model = _matmul_model(a.shape[0])
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "gemm.onnx"
        onnx.save(model, str(path))
        sess = OpenVINOSession(path, threads, "bf16")
        t = _time_calls(lambda: sess.run(["C"], {"A": a, "B": b}), repeats)
    return 2.0 * a.shape[0] ** 3 / t["min_s"] / 1e9
