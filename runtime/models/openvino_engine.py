"""OpenVINO as an optional engine for the bundle's ONNX graphs (``--engine openvino``).

The runtime's engine is onnxruntime's CPU provider; this module lets the *same* ONNX files
run on OpenVINO's CPU plugin instead, where the ``openvino`` package is installed
(``pip install 'diffren[openvino]'``). :class:`OpenVINOSession` mimics the part of
``onnxruntime.InferenceSession`` that :class:`runtime.bundle.Bundle` uses (``get_inputs``,
``get_outputs``, ``run``), so sampling loops, precision variants, stats and every check
stay the same code.

Choices (measured, results/BENCH.md, "engines" rows and the one-step table):

* **static shapes**: OpenVINO's CPU plugin is fastest on a model reshaped to the exact input
  shapes, so a graph is compiled once per distinct input-shape signature and kept (at most
  :data:`MAX_COMPILED` per graph, least recently used dropped). A sampling loop feeds one
  signature every step, so compilation happens once per clip size, outside the steps.
* ``INFERENCE_PRECISION_HINT``: ``f32`` for ``openvino`` — no silent bf16 on CPUs that have
  it — and ``bf16`` for ``openvino-bf16``, the measured speed/accuracy trade.
* ``PERFORMANCE_HINT = LATENCY`` and ``INFERENCE_NUM_THREADS`` = the bundle's threads.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from diffren.runtime.errors import BundleError

#: Engines :func:`runtime.bundle.load_bundle` accepts → OpenVINO inference precision (None: onnxruntime).
ENGINES: dict[str, str | None] = {"onnxruntime": None, "openvino": "f32", "openvino-bf16": "bf16"}
#: Compiled shape signatures kept per graph.
MAX_COMPILED = 4

_OV_TYPES = {"f32": "tensor(float)", "f16": "tensor(float16)", "f64": "tensor(double)", "i64": "tensor(int64)",
             "i32": "tensor(int32)"}


def openvino_module():
    try:
        import openvino as ov
    except ImportError:
        raise BundleError("--engine openvino needs the openvino package: pip install 'diffren[openvino]' "
                          "(or use the default engine, onnxruntime)") from None
    return ov


class _Port:
    """name / type / shape of one graph input or output, as onnxruntime's NodeArg reports them."""

    def __init__(self, port):
        self.name = port.get_any_name()
        self.type = _OV_TYPES.get(port.get_element_type().get_type_name(), str(port.get_element_type()))
        self.shape = [d.get_length() if d.is_static else None for d in port.get_partial_shape()]


class OpenVINOSession:
    """One ONNX graph on OpenVINO's CPU plugin, compiled per input-shape signature."""

    def __init__(self, path: Path, threads: int, precision: str = "f32"):
        ov = openvino_module()
        self.path = Path(path)
        self.core = ov.Core()
        self.config = {"INFERENCE_NUM_THREADS": int(threads), "INFERENCE_PRECISION_HINT": precision,
                       "PERFORMANCE_HINT": "LATENCY"}
        if precision == "bf16" and "BF16" not in self.core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            raise BundleError("--engine openvino-bf16: this CPU has no bf16 support (OpenVINO reports "
                              f"{', '.join(self.core.get_property('CPU', 'OPTIMIZATION_CAPABILITIES'))})")
        try:
            self.model = self.core.read_model(str(self.path))
        except Exception as e:  # OpenVINO raises RuntimeError with multi-line messages
            raise BundleError(f"{self.path}: OpenVINO cannot read the graph ({_first_line(e)})") from None
        self._inputs = [_Port(p) for p in self.model.inputs]
        self._outputs = [_Port(p) for p in self.model.outputs]
        self._compiled: OrderedDict = OrderedDict()
        #: distinct input-shape signatures compiled so far (compilations, for tests and the bench)
        self.compilations = 0

    def get_inputs(self):
        return list(self._inputs)

    def get_outputs(self):
        return list(self._outputs)

    def _request(self, feeds: dict[str, np.ndarray]):
        key = tuple((k, tuple(np.shape(v))) for k, v in sorted(feeds.items()))
        hit = self._compiled.get(key)
        if hit is not None:
            self._compiled.move_to_end(key)
            return hit
        model = self.model.clone()
        model.reshape({k: list(np.shape(v)) for k, v in feeds.items()})
        compiled = self.core.compile_model(model, "CPU", self.config)
        hit = (compiled, compiled.create_infer_request())
        self._compiled[key] = hit
        self.compilations += 1
        while len(self._compiled) > MAX_COMPILED:
            self._compiled.popitem(last=False)
        return hit

    def run(self, names, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        compiled, req = self._request(feeds)
        res = req.infer(feeds)
        # copies: the request's output buffers are reused by its next call
        return [np.array(res[compiled.output(n)], copy=True) for n in names]


def _first_line(e: BaseException) -> str:
    s = [line for line in str(e).strip().splitlines() if line.strip()]
    return (s[0] if s else type(e).__name__)[:300]
