"""Torch checkpoints back out of a model bundle: ``diffren train recover --bundle DIR --out CKPT_DIR``.

A bundle's ONNX graphs are the weights that ship; a training machine's checkpoints may be
gone (this project's dev machines keep nothing between sessions). This rebuilds, for every
checkpoint the bundle's manifest records (``training``: class, config, provenance), the
torch model whose export gives the bundle's graphs, so training can resume from what ships
(fine-tuning, distillation, new graphs in the same latent space).

How each weight is found:

* the model is built from the manifest's config, every parameter and buffer set to its own
  random "fingerprint" values, and each of its graphs exported afresh (export/onnx_export.py,
  the same code path as the bundle);
* each initializer of the fresh graph is matched to a parameter: by name (the exporter keeps
  state-dict names under the graph's role prefix, ``unet.``, ``vae.``, ``enc.``) or, for those
  the exporter renamed (``onnx::…``: GroupNorm affines reshaped to [C, 1, 1], Linear weights
  transposed into MatMul), by fingerprint value (reshaped or transposed);
* the fresh graph and the shipped graph are the same trace, so initializer names agree; the
  shipped value (fp16-stored weights, ``…_fp16``, widened to fp32) goes into the parameter.

Anything not found is an error unless no graph uses it (the VAE's log-variance half of the
encoder's output conv: the graphs export the posterior mean only). Those are named in the
checkpoint's ``extra.recovered.unused`` and keep zeros. Finally each graph is exported again
from the recovered model, stored as the bundle stores it (fp32 or fp16w), and run by
onnxruntime beside the shipped graph on random inputs at two shapes: they must agree to
REPRODUCE_REL_TOL, or recovery fails (:func:`check_against_bundle`; both errors it measures
are recorded in ``extra.recovered.check``).

Only graphs stored as fp32 or fp16w can be recovered (int8 variants are not read).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError

#: graph-wrapper attribute under which each role's model sits (export/onnx_export.py)
ROLE_PREFIX = {"vae": "vae.", "unet": "unet.", "env_encoder": "enc.", "gbuffer_decoder": "dec.",
               "guided_decoder": "", "guided_gbuffer_decoder": "",
               "pixel_inverse": ""}  # exported unwrapped
FP16_SUFFIX = "_fp16"
#: the recovered model, exported and stored as the bundle stores it, must give the shipped
#: graph's outputs to this relative error (same ops, same weights: float noise only)
REPRODUCE_REL_TOL = 1e-6


def _fingerprint_(model: torch.nn.Module, seed: int) -> dict[str, np.ndarray]:
    """Fill every parameter / persistent float buffer (the state dict) with distinct random
    values; return them by name. Non-persistent buffers are constants of the config."""
    g = torch.Generator().manual_seed(seed)
    prints = {}
    saved = set(model.state_dict())
    with torch.no_grad():
        for name, t in list(model.named_parameters()) + list(model.named_buffers()):
            if not t.is_floating_point() or name not in saved:
                continue
            t.copy_(torch.randn(t.shape, generator=g) * 0.05 + 0.01 * (1 + len(prints) % 7))
            prints[name] = t.detach().numpy().copy()
    return prints


def _initializers(path: Path) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    return {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}


def _match(value: np.ndarray, prints: dict[str, np.ndarray], taken: set[str]):
    """(parameter name, 'same' | 'reshape' | 'transpose') whose fingerprint is ``value``."""
    v = np.asarray(value, np.float32)
    for name, p in prints.items():
        if p.size != v.size or p.size < 2:
            continue
        if p.shape == v.shape and np.array_equal(p, v):
            return name, "same"
        if np.array_equal(p.ravel(), v.ravel()):
            return name, "reshape"
        if p.ndim == 2 and v.ndim == 2 and p.shape == v.shape[::-1] and np.array_equal(p.T, v):
            return name, "transpose"
    return None, None


def _graphs_of(bundle, ckpt: str):
    from diffren.export.bundle import GRAPH_SOURCES

    return [(g, role) for g, (c, role) in GRAPH_SOURCES.items() if c == ckpt and bundle.has_graph(g)]


def recover_model(bundle, ckpt: str, tmp: Path, log=print):
    """(model, config, extra) of checkpoint ``ckpt`` rebuilt from ``bundle``'s graphs."""
    from diffren.export.onnx_export import export_graph
    from diffren.train.checkpoint import MODEL_CLASSES, _config_from_dict

    entry = (bundle.manifest.get("training") or {}).get(ckpt)
    if not isinstance(entry, dict) or entry.get("class") not in MODEL_CLASSES:
        raise DiffrenError(f"{bundle.path}: the manifest records no model class for '{ckpt}'")
    cls, cfg_cls = MODEL_CLASSES[entry["class"]]
    cfg = _config_from_dict(cfg_cls, entry["config"])
    model = cls(cfg).eval()
    prints = _fingerprint_(model, seed=len(ckpt))
    graphs = _graphs_of(bundle, ckpt)
    if not graphs:
        raise DiffrenError(f"{bundle.path}: no graph of the bundle comes from '{ckpt}'")
    found: dict[str, np.ndarray] = {}
    for graph, role in graphs:
        if bundle.graph_precision(graph) not in ("fp32", "fp16w"):
            raise DiffrenError(f"{bundle.graph_file(graph)}: stored as {bundle.graph_precision(graph)}; "
                               f"only fp32 / fp16w graphs can be recovered")
        fresh = _initializers(export_graph(graph, {role: model}, tmp / f"{graph}.fresh.onnx"))
        shipped = _initializers(bundle.graph_file(graph))
        shipped = {(k[:-len(FP16_SUFFIX)] if k.endswith(FP16_SUFFIX) else k): v for k, v in shipped.items()}
        prefix = ROLE_PREFIX[role]
        taken: set[str] = set()
        for iname, fval in fresh.items():
            if iname not in shipped:
                raise DiffrenError(f"{bundle.graph_file(graph)}: has no initializer '{iname}' of a fresh export "
                                   f"(the bundle was exported by other model code; recovery needs the same)")
            sval = np.asarray(shipped[iname])
            if not np.issubdtype(fval.dtype, np.floating):
                if not np.array_equal(fval, sval):
                    raise DiffrenError(f"{bundle.graph_file(graph)}: constant '{iname}' differs from a fresh export")
                continue
            pname = iname[len(prefix):] if iname.startswith(prefix) and iname[len(prefix):] in prints else None
            how = "same" if pname is not None else None
            if pname is None:
                pname, how = _match(fval, prints, taken)
            if pname is None:  # a constant of the trace (not a weight): must agree with the bundle
                if fval.shape != sval.shape or not np.allclose(fval, sval.astype(np.float32), rtol=1e-3, atol=1e-6):
                    raise DiffrenError(f"{bundle.graph_file(graph)}: initializer '{iname}' matches no parameter")
                continue
            p = prints[pname]
            val = sval.astype(np.float32)
            if val.size != p.size:
                raise DiffrenError(f"{bundle.graph_file(graph)}: '{iname}' has {val.size} values, {pname} {p.size}")
            val = val.T if how == "transpose" else val
            found[pname] = val.reshape(p.shape)
            taken.add(pname)
    unused = [n for n in prints if n not in found]
    state = model.state_dict()
    with torch.no_grad():
        for n in prints:
            state[n].copy_(torch.from_numpy(found[n]) if n in found else torch.zeros_like(state[n]))
    model.load_state_dict(state)
    extra = {k: v for k, v in entry.items() if k not in ("class", "config")}
    extra["recovered"] = {"bundle": str(bundle.path), "graphs": [g for g, _ in graphs],
                          "sha256": {g: bundle.manifest["graphs"][g].get("sha256") for g, _ in graphs},
                          "unused": unused}
    log(f"recover: {ckpt} ({entry['class']}, {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters) "
        f"from {', '.join(g for g, _ in graphs)}" + (f"; not in any graph (zeros): {', '.join(unused)}" if unused else ""))
    return model, cfg, extra, graphs


def check_against_bundle(bundle, model, graphs, tmp: Path, seed: int = 3) -> dict[str, dict]:
    """Hold the recovered model against the shipped graphs, per graph:

    * ``rel_err``: the recovered model re-exported and stored as the bundle stores it
      (fp16w: export/precision.py ``fp16w_model``) against the shipped graph, both run by
      onnxruntime on the same random inputs (two shapes): the bundle is reproduced when this
      is 0 (up to float noise; recovery fails above REPRODUCE_REL_TOL);
    * ``torch_rel_err``: the shipped graph against the recovered torch model (export parity).
      For fp16w graphs this includes the fp16 rounding of the trace's own float constants
      (e.g. timestep-embedding frequencies), which no torch weight holds."""
    import onnx

    from diffren.export.onnx_export import _n_levels, example_inputs, export_graph, parity, run_onnx
    from diffren.export.precision import fp16w_model

    out = {}
    for graph, role in graphs:
        models = {role: model.eval()}
        path = export_graph(graph, models, tmp / f"{graph}.check.onnx")
        if bundle.graph_precision(graph) == "fp16w":
            onnx.save(fp16w_model(onnx.load(str(path)))[0], str(path))
        g = torch.Generator().manual_seed(seed)
        worst = 0.0
        for B, F in ((1, 2), (2, 3)):
            inputs = example_inputs(graph, models, B=B, F=F, generator=g)
            mine = run_onnx(path, graph, _n_levels(models), inputs)
            ref = run_onnx(bundle.graph_file(graph), graph, _n_levels(models), inputs)
            err = max(float(np.max(np.abs(x - y))) for x, y in zip(mine, ref))
            worst = max(worst, err / max(max(float(np.max(np.abs(y))) for y in ref), 1e-12))
        recs = parity(bundle.graph_file(graph), graph, models, shapes=((1, 2, None, None), (2, 3, None, None)), seed=seed)
        out[graph] = {"rel_err": worst, "torch_rel_err": max(r["rel_err"] for r in recs)}
    return out


def recover_checkpoints(bundle_dir, out_dir, names=None, log=print) -> dict:
    """Write ``out_dir/<name>.safetensors + .json`` for every checkpoint of the bundle (or
    ``names``); returns {name: {graph: relative error against the shipped graph}}."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.train.checkpoint import save_checkpoint

    bundle = load_bundle(bundle_dir)
    names = list(names or (bundle.manifest.get("training") or {}))
    if not names:
        raise DiffrenError(f"{bundle.path}: the manifest records no training entries to recover")
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    report = {}
    with tempfile.TemporaryDirectory(prefix="diffren-recover-") as d:
        tmp = Path(d)
        for name in names:
            model, cfg, extra, graphs = recover_model(bundle, name, tmp, log=log)
            errs = check_against_bundle(bundle, model, graphs, tmp)
            bad = {g: e["rel_err"] for g, e in errs.items() if not e["rel_err"] <= REPRODUCE_REL_TOL}
            if bad:
                raise DiffrenError(f"recover {name}: re-exporting the recovered model does not reproduce the bundle's "
                                   + ", ".join(f"{g} (relative error {e:.2g})" for g, e in bad.items()))
            extra["recovered"]["check"] = errs
            save_checkpoint(out_dir, name, model, cfg, extra)
            log(f"recover: {name} → {Path(out_dir) / name}.safetensors; re-export vs bundle / bundle vs torch, "
                "relative error " + ", ".join(f"{g} {e['rel_err']:.1e} / {e['torch_rel_err']:.1e}" for g, e in errs.items()))
            report[name] = errs
    return report
