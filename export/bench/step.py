"""One denoiser step (forward_unet) measured: onnxruntime per precision, true fp16 compute,
session tuning, torch eager (optional) and OpenVINO (optional)."""
from __future__ import annotations

import numpy as np

from .macs import count_macs
from .sessions import _ort_session
from .timing import _time_calls


def bench_step(bundle_dir, feeds, precisions, threads, repeats, want_torch, want_ov, log=print) -> dict:
    """One forward_unet evaluation: ORT per precision, true fp16, session tuning, torch, OpenVINO."""
    from diffren.runtime.models.bundle import load_bundle

    res: dict = {"graph": "forward_unet", "shapes": {k: list(np.shape(v)) for k, v in feeds.items()},
                 "threads": threads, "ort": {}, "notes": []}
    fp32 = load_bundle(bundle_dir, threads=threads)
    path32 = fp32.graph_file("forward_unet")
    try:
        res["flops"] = count_macs(path32, feeds)
    except ImportError:
        res["flops"] = None
        res["notes"].append("FLOP count skipped: the onnx package is not installed")
    ref = None
    for prec in precisions:
        b = load_bundle(bundle_dir, threads=threads, precision=prec)
        stored = prec == "fp32"  # the bundle's own graph, whatever its storage (fp32 or fp16w)
        if b.graph_precision("forward_unet") != prec and not stored:
            continue
        out = b.run("forward_unet", feeds)["F_x"]
        ref = out if stored else ref
        prec = b.graph_precision("forward_unet")
        t = _time_calls(lambda: b.run("forward_unet", feeds), repeats)
        t["file_bytes"] = b.graph_file("forward_unet").stat().st_size
        if ref is not None:
            t["max_abs_diff_vs_fp32"] = float(np.max(np.abs(out - ref)))
        res["ort"][prec] = t
    if res["flops"]:
        for prec, t in res["ort"].items():
            t["gflops"] = res["flops"]["gflop"] / t["median_s"]

    sess32 = _ort_session(path32, threads)
    cast = {i.name: np.ascontiguousarray(feeds[i.name], np.float32 if i.type == "tensor(float)" else np.int64)
            for i in sess32.get_inputs()}
    # true fp16 compute: the DESIGN's "fp16 is a storage format on the CPU provider", measured
    try:
        import onnx
        from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16
        from onnx import TensorProto, numpy_helper

        m16 = convert_float_to_float16(onnx.load(str(path32)), keep_io_types=True, disable_shape_infer=True,
                                       op_block_list=list(DEFAULT_OP_BLOCK_LIST) + ["Resize"])
        consts = {n.output[0]: n for n in m16.graph.node if n.op_type == "Constant"}
        for node in m16.graph.node:
            if node.op_type == "Resize":
                for k in (1, 2):
                    c = consts.get(node.input[k]) if len(node.input) > k else None
                    if c is not None and c.attribute[0].t.data_type == TensorProto.FLOAT16:
                        a = numpy_helper.to_array(c.attribute[0].t).astype(np.float32)
                        c.attribute[0].t.CopyFrom(numpy_helper.from_array(a, c.attribute[0].t.name))
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3
        s16 = ort.InferenceSession(m16.SerializeToString(), so, providers=["CPUExecutionProvider"])
        o16 = s16.run(None, cast)[0]
        t = _time_calls(lambda: s16.run(None, cast), repeats)
        t["max_abs_diff_vs_fp32"] = float(np.max(np.abs(o16 - ref))) if ref is not None else None
        t["casts_in_graph"] = sum(1 for n in m16.graph.node if n.op_type == "Cast")
        res["true_fp16"] = t
    except Exception as e:  # onnx missing, or a converter that cannot handle the graph
        res["true_fp16"] = None
        res["notes"].append(f"true fp16 compute not measured ({type(e).__name__}: {str(e)[:120]})")

    # session tuning (measured, not assumed)
    tuning = {}
    dims = {"B": cast["x"].shape[0], "F": cast["x"].shape[1], "h": cast["x"].shape[3], "w": cast["x"].shape[4]}
    for name, kw in (("dynamic (shipped)", {}), ("override B=1", {"overrides": {"B": dims["B"]}}),
                     ("override B,F,h,w", {"overrides": dims}), ("allow_spinning=1", {"spinning": True})):
        try:
            s = _ort_session(path32, threads, **kw)
            tuning[name] = _time_calls(lambda s=s: s.run(None, cast), repeats)
        except Exception as e:
            tuning[name] = {"error": str(e)[:200]}
    io = sess32.io_binding()
    for k, v in cast.items():
        io.bind_cpu_input(k, v)
    out_buf = np.empty(cast["x"].shape, np.float32)
    io.bind_output("F_x", "cpu", 0, np.float32, list(out_buf.shape), out_buf.ctypes.data)
    tuning["io binding (preallocated output)"] = _time_calls(lambda: sess32.run_with_iobinding(io), repeats)
    res["session_tuning"] = tuning

    if want_torch:  # torch and onnx are optional: without either, the row is left out with a note
        try:
            import torch  # noqa: F401  (optional: only this comparison uses it)
        except ImportError:
            res["torch"] = None
            res["notes"].append("torch eager skipped: torch is not installed")
        else:
            try:
                import onnx  # noqa: F401  (the comparison reads the graph with it)
            except ImportError:
                res["torch"] = None
                res["notes"].append("torch eager skipped: the onnx package is not installed (it reads the graph)")
            else:
                from .torch_ref import _torch_eager  # the only import of torch_ref: torch is there

                try:
                    res["torch"] = _torch_eager(path32, cast, threads, repeats, ref)
                except Exception as e:
                    res["torch"] = None
                    res["notes"].append(f"torch eager failed ({type(e).__name__}: {str(e)[:160]})")
    else:
        res["notes"].append("torch eager skipped (--no-torch)")
    if want_ov:
        res["openvino"] = _openvino(bundle_dir, res, cast, threads, repeats, ref, precisions)
    else:
        res["notes"].append("OpenVINO skipped (--no-openvino)")
    log("bench: denoiser step measured")
    return res


def _openvino(bundle_dir, res, cast, threads, repeats, ref, precisions):
    """One forward_unet step on OpenVINO through the runtime's own engine
    (runtime/openvino_engine.py: static shapes, LATENCY hint, explicit inference precision)."""
    try:
        import openvino as ov
    except ImportError:
        res["notes"].append("OpenVINO skipped: not installed (pip install openvino)")
        return None
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.models.openvino_engine import OpenVINOSession

    out = {"version": ov.__version__}

    def step(path, precision):
        sess = OpenVINOSession(path, threads, precision)
        o = sess.run(["F_x"], cast)[0]  # compiles for these shapes
        t = _time_calls(lambda: sess.run(["F_x"], cast), repeats)
        t["max_abs_diff_vs_ort_fp32"] = float(np.max(np.abs(o - ref))) if ref is not None else None
        return t

    for prec in precisions:
        b = load_bundle(bundle_dir, precision=prec)
        if b.graph_precision("forward_unet") != prec and prec != "fp32":
            continue
        prec = b.graph_precision("forward_unet")
        try:
            out[prec] = step(b.graph_file("forward_unet"), "f32")
        except Exception as e:
            out[prec] = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
    res["notes"].append("OpenVINO: CPU plugin through runtime/openvino_engine.py (INFERENCE_PRECISION_HINT=f32, no "
                        "silent bf16; static shapes; LATENCY hint; same thread count)")
    try:  # bf16 compute where the CPU has it (AVX512-BF16 / AMX): the same file, a measured accuracy cost
        if "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            out["bf16 compute"] = step(load_bundle(bundle_dir).graph_file("forward_unet"), "bf16")
            res["notes"].append("OpenVINO bf16 compute: INFERENCE_PRECISION_HINT=bf16 on the stored graph (this CPU "
                                "reports BF16); its % of peak is against the bf16 GEMM peak; offered as --engine openvino-bf16")
    except Exception as e:
        out["bf16 compute"] = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
    return out
