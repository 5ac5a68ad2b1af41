"""Precision variants of every bundle graph (issue #5 part 2): ``fp16w`` and ``int8``.

``make_variants(bundle_dir, precisions=("fp16w", "int8"), calib_clips=[...])`` writes, next
to each fp32 graph ``NAME.onnx``, ``NAME.fp16w.onnx`` and/or ``NAME.int8.onnx`` and records
each in manifest.json under the graph's entry (backward compatible: a runtime that does not
know ``variants`` still reads the fp32 ``file``)::

    "graphs": {"forward_unet": {"file": "forward_unet.onnx", "sha256": …, "precision": "fp32", …,
               "variants": {"int8": {"file": "forward_unet.int8.onnx", "sha256": …, "precision": "int8",
                                     "max_abs_err_vs_fp32": …, "rel_err_vs_fp32": …, …}}}}

* ``fp16w`` — fp16 *storage*: every float32 weight (initializer, and Constant node, of at
  least :data:`FP16W_MIN_ELEMENTS` values whose magnitudes fit fp16) is stored as float16
  and followed by a Cast to float32. The file is about half the fp32 one (weights dominate a
  trained graph); onnxruntime's constant folding turns the Cast(initializer) pairs back into
  float32 initializers at session creation, so the optimised graph — and the latency — are
  fp32's; :func:`fp16w_folded` checks that on the optimised graph and the manifest records
  it (``casts_folded``). The only change is the rounding of the weights to fp16.
* ``int8`` — static QDQ quantisation (``quantize_static``, ``QuantFormat.QDQ``, U8S8:
  asymmetric uint8 activations, symmetric per-channel int8 weights of 7 bits
  (``reduce_range``: without VNNI, x86 kernels sum u8 × s8 pairs in a saturating int16, and
  |w| ≤ 64 is what keeps every sum in range: runtime/cpu.py) — the operand types of
  the x86 VNNI / AMX integer kernels of onnxruntime's MLAS) of the Conv ops only, *with*
  their outputs quantised, so that onnxruntime fuses every DQ → Conv → Q into one
  QLinearConv (checked: :func:`int8_fused`). Measured on the shipped forward UNet (one
  thread): that graph 1.25× faster than fp32, where the first variant (S8S8, Conv + MatMul +
  Gemm, outputs left float so that no normalisation saw a rounded input) was 1.4× *slower*:
  with no Q after a Conv there is nothing to fuse, and the graph ran float convs plus the
  (de)quantisation. The attention MatMuls stay float (quantising them too measured no
  faster); their weights are stored as fp16 (as fp16w, folded back to fp32 at load). Calibrated on the graphs' *real*
  inputs: the fp32 bundle is run through :class:`runtime.pipeline.Renderer` on the
  calibration clips (decompose every buffer, the one-step model if present, forward render
  from the clip's G-buffers under its env map) with a Karras schedule of ``calib_steps``
  Euler steps, and every graph input is recorded — for the UNets that is c_in·x_σ at each σ
  of the schedule, which matters because activation ranges shift with σ.
  ``quantize_dynamic`` is not used: it emits ConvInteger, which the CPU provider lacks.

True fp16 *compute* is not offered: on onnxruntime's CPU provider Conv / Gemm / Resize are
float-only, the graph gets wrapped in Casts and runs slower (DESIGN §7);
:func:`fp16_compute_model` builds such a graph so that the claim can be measured
(``diffren bench`` and tests/test_precision.py do).

Errors vs fp32 (``max_abs_err_vs_fp32``; ``rel_err_vs_fp32`` = max |variant − fp32| / max
|fp32|; ``rms_rel_err_vs_fp32`` = ‖variant − fp32‖₂ / ‖fp32‖₂; over every output) are measured on recorded inputs held out from calibration
(``held_out``: false when a graph had too few recorded runs to hold any out, e.g. the env
encoder on one short clip).
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from diffren.runtime.models.bundle import MANIFEST, load_bundle, sha256_file

#: Precisions this module makes (fp32 is the bundle's own graph).
PRECISIONS = ("fp16w", "int8")
#: Op types quantised by the int8 variant (everything else stays float).
INT8_OP_TYPES = ("Conv",)
#: Bits of the int8 variants' weights: 7 (onnxruntime's reduce_range, |w| ≤ 64) so that the
#: u8 × s8 pair sums of the non-VNNI x86 kernels cannot saturate int16 (runtime/cpu.py): the
#: same file is exact on every x86 CPU. Measured cost against 8 bits: README, results/BENCH.md.
INT8_WEIGHT_BITS = 7
#: Graphs without an int8 variant, and why (recorded in the manifest as ``int8_excluded``; the
#: runtime then runs them as stored under ``--precision int8``): the guided decoders' input
#: carries the classic answer they refine (the composite, the joint decoder's codes), which a
#: quantised input would round to 8 bits before the residual is added. Measured on the stage-4
#: bundle: OpenVINO's int8 run of guided_gbuffer_decoder put metallic 22.5 dB from fp32, where
#: every other graph is 27–40 dB.
INT8_EXCLUDED = {
    "guided_decoder": "its input carries the classic composite it refines; int8 would round it",
    "guided_gbuffer_decoder": "its input carries the joint decoder's codes it refines; int8 would round them",
    "material_head": "its input carries the estimate it adds its residual to; int8 would round it",
}
#: Smallest float tensor stored as fp16 in the fp16w variant (scalars stay fp32: no gain).
FP16W_MIN_ELEMENTS = 16
_FP16_MAX = 65504.0


def variant_file(graph_file: str, precision: str) -> str:
    """``forward_unet.onnx`` → ``forward_unet.int8.onnx``."""
    stem = graph_file[:-5] if graph_file.endswith(".onnx") else graph_file
    return f"{stem}.{precision}.onnx"


# --------------------------------------------------------------------------- fp16 storage


def fp16w_model(model, min_elements: int = FP16W_MIN_ELEMENTS, skip_qdq: bool = True):
    """A copy of ``model`` whose float32 weights are stored as float16 + Cast-to-float32.

    ``skip_qdq``: initializers read by QuantizeLinear / DequantizeLinear (the scales of an
    int8 graph) stay float32, so onnxruntime's QDQ fusion sees them as they were; the float
    weights of an int8 graph's unquantised ops (attention and linear layers) are converted.

    Returns (model, stats) with stats = {"tensors": n converted, "values": their element count,
    "kept_fp32": n too large for fp16}. Graph inputs/outputs and their dtypes are unchanged.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    casts, stats = [], {"tensors": 0, "values": 0, "kept_fp32": 0}
    taken = {i.name for i in g.initializer} | {o for n in g.node for o in n.output} | {i.name for i in g.input}

    def fresh(base):
        name, k = f"{base}_fp16", 0
        while name in taken:
            k += 1
            name = f"{base}_fp16_{k}"
        taken.add(name)
        return name

    def fits(a):
        return a.size >= min_elements and np.all(np.isfinite(a)) and float(np.max(np.abs(a), initial=0.0)) <= _FP16_MAX

    graph_inputs = {i.name for i in g.input}
    qdq = {x for n in g.node if n.op_type in ("QuantizeLinear", "DequantizeLinear") for x in n.input} if skip_qdq else set()
    for init in g.initializer:
        if init.data_type != TensorProto.FLOAT or init.name in graph_inputs or init.name in qdq:
            continue
        a = numpy_helper.to_array(init)
        if a.size < min_elements:
            continue
        if not fits(a):
            stats["kept_fp32"] += 1
            continue
        name = init.name
        half = fresh(name)
        init.CopyFrom(numpy_helper.from_array(a.astype(np.float16), half))
        casts.append(helper.make_node("Cast", [half], [name], to=TensorProto.FLOAT, name=f"{half}_to_fp32"))
        stats["tensors"] += 1
        stats["values"] += int(a.size)
    for node in g.node:
        if node.op_type != "Constant" or len(node.attribute) != 1 or node.attribute[0].name != "value":
            continue
        t = node.attribute[0].t
        if t.data_type != TensorProto.FLOAT:
            continue
        a = numpy_helper.to_array(t)
        if a.size < min_elements or not fits(a):
            continue
        out = node.output[0]
        half = fresh(out)
        node.output[0] = half
        node.attribute[0].t.CopyFrom(numpy_helper.from_array(a.astype(np.float16), half))
        casts.append((node, helper.make_node("Cast", [half], [out], to=TensorProto.FLOAT, name=f"{half}_to_fp32")))
        stats["tensors"] += 1
        stats["values"] += int(a.size)
    # initializer casts first; a Constant's cast right after its Constant (topological order)
    nodes = [c for c in casts if not isinstance(c, tuple)]
    after = {id(c[0]): c[1] for c in casts if isinstance(c, tuple)}
    for node in g.node:
        nodes.append(node)
        if id(node) in after:
            nodes.append(after[id(node)])
    del g.node[:]
    g.node.extend(nodes)
    return m, stats


def fp16w_folded(path) -> dict:
    """Does onnxruntime fold the fp16w graph's Cast(fp16 weight) nodes back to fp32 weights?

    Optimises the graph as :class:`runtime.bundle.Bundle` does (ORT_ENABLE_ALL, CPU) into a
    temporary file and counts Casts whose input is an initializer, and fp16 initializers.
    """
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto

    with tempfile.TemporaryDirectory(prefix="diffren-fold-") as d:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = 1
        so.log_severity_level = 3
        so.optimized_model_filepath = os.path.join(d, "opt.onnx")
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        opt = onnx.load(so.optimized_model_filepath)
    inits = {i.name: i for i in opt.graph.initializer}
    casts = sum(1 for n in opt.graph.node if n.op_type == "Cast" and n.input and n.input[0] in inits)
    fp16 = sum(1 for i in inits.values() if i.data_type == TensorProto.FLOAT16)
    return {"casts_of_initializers_left": casts, "fp16_initializers_left": fp16, "casts_folded": casts == 0 and fp16 == 0}


def fp16_compute_model(model):
    """True fp16 compute (for measurement only; not a shipped variant): every op in fp16,
    graph inputs/outputs kept float32 (onnxruntime.transformers.float16)."""
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    from onnx import TensorProto, numpy_helper

    # Resize runs in fp32 between casts (its scales input must be float32 by the ONNX spec)
    m = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=True,
                                 op_block_list=list(DEFAULT_OP_BLOCK_LIST) + ["Resize"])
    consts = {n.output[0]: n for n in m.graph.node if n.op_type == "Constant"}
    for node in m.graph.node:  # the converter still turned Resize's roi/scales constants to fp16
        if node.op_type != "Resize":
            continue
        for k in (1, 2):
            c = consts.get(node.input[k]) if len(node.input) > k else None
            if c is not None and c.attribute[0].t.data_type == TensorProto.FLOAT16:
                a = numpy_helper.to_array(c.attribute[0].t).astype(np.float32)
                c.attribute[0].t.CopyFrom(numpy_helper.from_array(a, c.attribute[0].t.name))
    return m


# --------------------------------------------------------------------------- calibration data


def record_graph_inputs(bundle_dir, clips: Sequence, steps: int = 8, sampler: str = "euler", seed: int = 0,
                        max_frames: int | None = None, log=print) -> dict[str, list[dict]]:
    """Run the fp32 bundle on ``clips`` and record every graph's inputs, per graph in call order.

    Per clip: decompose all G-buffers (``steps`` steps of ``sampler`` on the bundle's Karras
    schedule), the one-step deterministic model if the bundle has it, and a forward render
    from the clip's own G-buffers under its env map; with a tiny VAE, its decoder on the full
    encoder's RGB latents, then a decomposition and the G-buffers' encoding through it; with a
    G-buffer decoder (and a guided one), a decomposition through it (each). At most ``max_frames`` frames (default:
    the bundle's ``train_frames``) of each clip are used.
    """
    from diffren.runtime.io.formats import GBUFFERS, read_clip
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(bundle_dir)  # fp32
    # one buffer per denoiser call (buffer_batch=1): one recorded run per buffer and σ, the
    # calibration and held-out sets spread over both; the graphs take any batch at run time
    renderer = Renderer(bundle, vae="full", buffer_batch=1)
    has_tiny = bundle.has_graph("vae_encoder_tiny") and bundle.has_graph("vae_decoder_tiny")
    tiny = Renderer(bundle, vae="tiny", buffer_batch=1, gbuffer_decoder="per-buffer") if has_tiny else None
    joint = Renderer(bundle, vae="tiny" if has_tiny else "full", buffer_batch=1, gbuffer_decoder="joint") \
        if bundle.has_graph("gbuffer_decoder") else None
    guided = Renderer(bundle, vae="tiny" if has_tiny else "full", buffer_batch=1, gbuffer_decoder="guided") \
        if bundle.has_graph("gbuffer_decoder") and bundle.has_graph("guided_gbuffer_decoder") else None
    frames = int(max_frames or renderer.window)
    records: dict[str, list[dict]] = {}
    orig = bundle.run

    def run(name, feeds):
        records.setdefault(name, []).append({k: np.array(v, copy=True) for k, v in feeds.items()})
        return orig(name, feeds)

    bundle.run = run
    for path in clips:
        t0 = time.perf_counter()
        clip = read_clip(path)
        bufs = {k: v[:frames] for k, v in clip.buffers.items()}
        cams = clip.cameras[:frames] if clip.cameras is not None else None
        e2w = clip.env_to_world[:frames] if clip.env_to_world is not None else None
        if "rgb" in bufs:
            renderer.decompose(bufs["rgb"], GBUFFERS, steps, sampler, seed, alpha=bufs.get("alpha"))
            if bundle.has_graph("inverse_unet_det"):
                renderer.decompose(bufs["rgb"], GBUFFERS, det=True, alpha=bufs.get("alpha"))
        gb = {b: bufs[b] for b in GBUFFERS if b in bufs}
        if gb and clip.env is not None:
            if "alpha" in bufs:
                gb["alpha"] = bufs["alpha"]
            renderer.render(gb, clip.env, cams, e2w, steps=steps, sampler=sampler, seed=seed)
        if tiny is not None and "rgb" in bufs:  # the tiny VAE's inputs: images in, full-VAE-space latents out
            tiny.decode_latents(renderer.encode_rgb(bufs["rgb"])[0][0])
            # decoder inputs of G-buffer latents: the one-step model's (no second sampling run)
            use_det = bundle.has_graph("inverse_unet_det")
            tiny.decompose(bufs["rgb"], GBUFFERS, 1, sampler, seed, det=use_det, alpha=bufs.get("alpha"))
            if gb:
                tiny.encode_gbuffers(gb)
        if joint is not None and "rgb" in bufs:  # the G-buffer decoder's inputs: the one-step model's latents
            use_det = bundle.has_graph("inverse_unet_det")
            joint.decompose(bufs["rgb"], GBUFFERS, 1, sampler, seed, det=use_det, alpha=bufs.get("alpha"))
        if guided is not None and "rgb" in bufs:  # the guided G-buffer decoder's inputs, from the same latents
            use_det = bundle.has_graph("inverse_unet_det")
            guided.decompose(bufs["rgb"], GBUFFERS, 1, sampler, seed, det=use_det, alpha=bufs.get("alpha"))
        log(f"calibration: {path}: {sum(map(len, records.values()))} graph runs recorded "
            f"({time.perf_counter() - t0:.1f} s)")
    missing = [g for g in bundle.manifest["graphs"] if g not in records]
    if missing:
        raise ValueError(f"calibration clips never ran graph(s) {', '.join(missing)} (clips need R,G,B, "
                         f"G-buffers and an env map)")
    return records


def split_records(recs: list[dict], max_calib: int, max_eval: int = 4, seed: int = 0) -> tuple[list, list, bool]:
    """(calibration feeds, held-out evaluation feeds, held_out): evenly spread over the recorded
    runs (so over σ for the UNets); with fewer than 2 runs the evaluation reuses them."""
    n = len(recs)
    if n < 2:
        return list(recs), list(recs), False
    n_eval = max(1, min(max_eval, n // 5))
    eval_idx = set(np.linspace(0, n - 1, n_eval + 2).round().astype(int)[1:-1].tolist()) or {n // 2}
    rest = [i for i in range(n) if i not in eval_idx]
    pick = np.linspace(0, len(rest) - 1, min(max_calib, len(rest))).round().astype(int)
    calib = [recs[rest[i]] for i in sorted(set(pick.tolist()))]
    return calib, [recs[i] for i in sorted(eval_idx)], True


# --------------------------------------------------------------------------- int8


def quantize_int8(src, dst, calib_feeds: list[dict], per_channel: bool = True, activation: str = "uint8",
                  op_types: Sequence[str] = INT8_OP_TYPES, weight_bits: int = INT8_WEIGHT_BITS) -> dict:
    """Static QDQ int8 (``activation`` uint8 (U8S8, default) or int8 (S8S8); per-channel int8
    weights of ``weight_bits`` bits: 7 = onnxruntime's ``reduce_range``, |w| ≤ 64, exact on
    every x86 CPU; 8 = full range, exact only with VNNI / AMX, runtime/cpu.py) of ``op_types``
    in ``src`` → ``dst``, with activation ranges (MinMax) over ``calib_feeds``. Returns a
    summary dict."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self, feeds):
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    if weight_bits not in (7, 8):
        raise ValueError(f"weight_bits must be 7 or 8, got {weight_bits!r}")
    if activation not in ("uint8", "int8"):
        raise ValueError(f"activation must be uint8 or int8, got {activation!r}")
    act_type = QuantType.QUInt8 if activation == "uint8" else QuantType.QInt8
    model = onnx.load(str(src))
    input_types = {i.name: onnx.helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type) for i in model.graph.input}
    feeds = [{k: np.ascontiguousarray(v, dtype=input_types[k]) for k, v in f.items() if k in input_types}
             for f in calib_feeds]
    with tempfile.TemporaryDirectory(prefix="diffren-q-") as d:
        pre = Path(d) / "pre.onnx"
        try:  # shape inference + basic optimisation before quantisation (the documented preprocessing)
            from onnxruntime.quantization.shape_inference import quant_pre_process

            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
            inp = pre
        except Exception:
            inp = Path(src)
        quantize_static(
            str(inp), str(dst), Reader(feeds),
            quant_format=QuantFormat.QDQ, op_types_to_quantize=list(op_types), per_channel=per_channel,
            reduce_range=weight_bits == 7,
            activation_type=act_type, weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
            # MinMax calibration keeps only per-tensor ReduceMin/ReduceMax scalars per sample, so
            # memory does not grow with the activations (CalibMaxIntermediateOutputs would be of no
            # use, and onnxruntime 1.32 drops the collected ranges when it is set)
            # Conv outputs are quantised too: DQ → Conv → Q is the pattern onnxruntime fuses into
            # QLinearConv (left float, the graph runs float convs between Q/DQ pairs: slower)
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
    q = onnx.load(str(dst), load_external_data=False)
    ops = {}
    for n in q.graph.node:
        ops[n.op_type] = ops.get(n.op_type, 0) + 1
    return {"quantized_op_types": list(op_types), "quant_format": "QDQ", "activation_type": activation,
            "weight_type": "int8", "weight_bits": int(weight_bits), "reduce_range": weight_bits == 7,
            "per_channel": bool(per_channel), "calibrate_method": "MinMax",
            "calib_samples": len(feeds), "quantize_linear_nodes": ops.get("QuantizeLinear", 0),
            "dequantize_linear_nodes": ops.get("DequantizeLinear", 0)}


def int8_fused(path) -> dict:
    """How many Conv ops onnxruntime runs as QLinearConv in the optimised int8 graph, and how
    many stay float ``Conv``/``FusedConv`` (an unfused DQ → Conv pair runs as float)."""
    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="diffren-q8-") as d:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED  # portable, no NCHWc layout
        so.intra_op_num_threads = 1
        so.log_severity_level = 3
        so.optimized_model_filepath = os.path.join(d, "opt.onnx")
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        ops = [n.op_type for n in onnx.load(so.optimized_model_filepath).graph.node]
    return {"qlinear_conv": ops.count("QLinearConv"), "float_conv": ops.count("Conv") + ops.count("FusedConv")}


# --------------------------------------------------------------------------- errors vs fp32


def _session(path, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


_NP = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(int64)": np.int64,
       "tensor(double)": np.float64, "tensor(int32)": np.int32}


def run_feeds(sess, feeds: dict) -> list[np.ndarray]:
    cast = {i.name: np.ascontiguousarray(feeds[i.name], dtype=_NP[i.type]) for i in sess.get_inputs()}
    return sess.run(None, cast)


def compare_to_fp32(fp32_path, variant_path, feeds: list[dict]) -> dict:
    """max |variant − fp32| and its ratio to max |fp32| over every output of every feed."""
    a, b = _session(fp32_path), _session(variant_path)
    err, ref, se, sr = 0.0, 0.0, 0.0, 0.0
    finite = True
    for f in feeds:
        for x, y in zip(run_feeds(a, f), run_feeds(b, f)):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            finite &= bool(np.all(np.isfinite(y)))
            d = x - y
            err = max(err, float(np.max(np.abs(d))))
            ref = max(ref, float(np.max(np.abs(x))))
            se += float(np.sum(d * d))
            sr += float(np.sum(x * x))
    return {"max_abs_err_vs_fp32": err, "rel_err_vs_fp32": err / max(ref, 1e-12),
            "rms_rel_err_vs_fp32": float(np.sqrt(se / max(sr, 1e-24))), "max_abs_fp32": ref,
            "finite": finite, "eval_samples": len(feeds)}


# --------------------------------------------------------------------------- the variants


def _atomic_save(model, path: Path) -> None:
    import onnx

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        onnx.save(model, str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def make_variants(bundle_dir, precisions: Iterable[str] = PRECISIONS, calib_clips: Sequence = (), *,
                  calib_steps: int = 8, max_calib_samples: int = 24, graphs: Sequence[str] | None = None,
                  log=print) -> dict:
    """Write the precision variants of every graph of ``bundle_dir`` and record them in its manifest.

    ``precisions``: any of :data:`PRECISIONS`. ``calib_clips``: clip directories (DESIGN §3.1,
    with R,G,B, G-buffers and env map) whose real graph inputs calibrate int8 and measure the
    variants' error vs fp32 (needed for int8; fp16w without clips is measured on random
    inputs of the manifest's shapes). ``graphs``: restrict to these graphs. Returns the
    updated manifest (written atomically to manifest.json).
    """
    bundle_dir = Path(bundle_dir)
    precisions = list(dict.fromkeys(precisions))
    bad = [p for p in precisions if p not in PRECISIONS]
    if bad:
        raise ValueError(f"unknown precision '{bad[0]}'; choose from {', '.join(PRECISIONS)} (fp32 is the bundle itself)")
    clips = [Path(c) for c in calib_clips]
    if "int8" in precisions and not clips:
        raise ValueError("int8 needs calibration clips (clip directories with R,G,B, G-buffers and an env map)")
    load_bundle(bundle_dir)  # the fp32 bundle must be valid (checksums) before it is extended
    mpath = bundle_dir / MANIFEST
    manifest = json.loads(mpath.read_text())
    names = [g for g in manifest["graphs"] if graphs is None or g in graphs]

    if clips:
        records = record_graph_inputs(bundle_dir, clips, steps=calib_steps, log=log)
    else:
        records = {g: [_random_feeds(manifest["graphs"][g], manifest, seed=i) for i in range(2)] for g in names}
    for g in names:
        entry = manifest["graphs"][g]
        src = bundle_dir / entry["file"]
        calib, held, held_out = split_records(records[g], max_calib_samples)
        variants = dict(entry.get("variants") or {})
        for p in precisions:
            if p == "int8" and g in INT8_EXCLUDED:
                entry["int8_excluded"] = INT8_EXCLUDED[g]
                log(f"{g}.int8: not made ({INT8_EXCLUDED[g]})")
                continue
            dst = bundle_dir / variant_file(entry["file"], p)
            t0 = time.perf_counter()
            rec: dict = {"precision": p}
            if p == "fp16w":
                import onnx

                model, stats = fp16w_model(onnx.load(str(src)))
                _atomic_save(model, dst)
                rec.update(stats=stats, **fp16w_folded(dst))
                if not rec["casts_folded"]:
                    log(f"{g}: warning: onnxruntime left {rec['casts_of_initializers_left']} weight casts unfolded")
            else:
                tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
                try:
                    rec.update(quantize_int8(src, tmp, calib))
                    # the float weights left (attention / linear layers) stored as fp16, as fp16w
                    import onnx

                    model, st = fp16w_model(onnx.load(str(tmp)))
                    _atomic_save(model, tmp)
                    rec["fp16_weights"] = {**st, **fp16w_folded(tmp)}
                    rec.update(int8_fused(tmp))
                    os.replace(tmp, dst)
                finally:
                    if tmp.exists():
                        tmp.unlink()
                rec["calibration"] = {"clips": [str(c) for c in clips], "steps": int(calib_steps),
                                      "sampler": "euler", "recorded_runs": len(records[g])}
            rec.update(compare_to_fp32(src, dst, held))
            rec["held_out"] = held_out
            rec["eval_inputs"] = ("graph inputs recorded from the fp32 pipeline on the calibration clips" if clips
                                  else "random inputs of the manifest's shapes (no calibration clips given)")
            rec.update(file=dst.name, sha256=sha256_file(dst), bytes=dst.stat().st_size,
                       bytes_fp32=src.stat().st_size)
            rec = {"file": rec.pop("file"), "sha256": rec.pop("sha256"), **rec}
            variants[p] = rec
            log(f"{g}.{p}: {rec['bytes'] / 1e6:.2f} MB (fp32 {rec['bytes_fp32'] / 1e6:.2f} MB), max |Δ| vs fp32 "
                f"{rec['max_abs_err_vs_fp32']:.3g} (relative {rec['rel_err_vs_fp32']:.2g}), "
                f"{time.perf_counter() - t0:.1f} s")
        entry["variants"] = variants
    tmp = mpath.with_name(f".{MANIFEST}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, mpath)
    return manifest


def store_fp16w(bundle_dir, log=print) -> dict:
    """Make fp16w the bundle's *storage*: each graph's own file is replaced by its fp16w form
    (half the bytes; onnxruntime folds the weights back to fp32 at load, so compute and
    latency are fp32's — checked per graph, ``casts_folded``). The graph entry records
    ``precision: "fp16w"``, ``weights: "fp16"`` and the error against the fp32 graph it
    replaced (random inputs of the manifest's shapes; tests/test_precision.py and the bench
    measure the end-to-end quality). An existing fp16w variant file becomes redundant and is
    removed; other variants (int8, made from the fp32 graphs before) are kept. Returns the
    updated manifest (written atomically)."""
    import onnx

    bundle_dir = Path(bundle_dir)
    mpath = bundle_dir / MANIFEST
    manifest = json.loads(mpath.read_text())
    for g, entry in manifest["graphs"].items():
        if entry.get("precision") == "fp16w":
            continue
        src = bundle_dir / entry["file"]
        model, stats = fp16w_model(onnx.load(str(src)))
        tmp = src.with_name(f".{src.name}.fp16w-{os.getpid()}")
        try:
            _atomic_save(model, tmp)
            rec = compare_to_fp32(src, tmp, [_random_feeds(entry, manifest, seed=i) for i in range(2)])
            rec.update(fp16w_folded(tmp), stats=stats, bytes_fp32=src.stat().st_size)
            os.replace(tmp, src)
        finally:
            if tmp.exists():
                tmp.unlink()
        variants = dict(entry.get("variants") or {})
        old = variants.pop("fp16w", None)
        if old and (bundle_dir / old["file"]).is_file():
            (bundle_dir / old["file"]).unlink()
        entry.update(sha256=sha256_file(src), bytes=src.stat().st_size, precision="fp16w", weights="fp16",
                     storage=rec)
        if variants:
            entry["variants"] = variants
        else:
            entry.pop("variants", None)
        log(f"{g}: stored fp16w, {entry['bytes'] / 1e6:.2f} MB (fp32 {rec['bytes_fp32'] / 1e6:.2f} MB), "
            f"max |Δ| vs fp32 {rec['max_abs_err_vs_fp32']:.3g} (relative {rec['rel_err_vs_fp32']:.2g})"
            + ("" if rec["casts_folded"] else ", warning: weight casts left unfolded"))
    tmp = mpath.with_name(f".{MANIFEST}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, mpath)
    return manifest


def _random_feeds(entry: dict, manifest: dict, seed: int = 0) -> dict:
    """Random inputs for a graph from its manifest shapes (symbolic dims: B=1, F=2, image 64 px)."""
    rng = np.random.default_rng(seed)
    size = {"B": 1, "F": 2, "N": 2, "H": 64, "W": 64}
    base = 64 // 8
    out = {}
    for i in entry["inputs"]:
        shape = []
        for d in i["shape"]:
            if isinstance(d, int):
                shape.append(d)
            elif d in size:
                shape.append(size[d])
            else:  # h, w, h_k (or hk), w_k: latent sizes per level
                digits = d.lstrip("hw_")
                k = int(digits) if digits.isdigit() else 0
                n = base
                for _ in range(k):
                    n = -(-n // 2)
                shape.append(n)
        if i["name"] == "frames":  # pixel_inverse: the N images are one clip
            out[i["name"]] = np.full(shape, size["N"], np.int64)
        elif i["dtype"].startswith("int"):
            out[i["name"]] = np.zeros(shape, np.int64)
        elif i["name"] == "c_noise":
            out[i["name"]] = rng.uniform(np.log(0.02) / 4, np.log(80) / 4, shape).astype(np.float32)
        else:
            out[i["name"]] = rng.standard_normal(shape).astype(np.float32)
    return out
