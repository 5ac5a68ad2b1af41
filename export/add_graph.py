"""Add one optional graph, exported from its checkpoint, to an existing bundle.

    python -m diffren.export.add_graph --bundle runtime/assets/bundle --ckpt CKPT_DIR --graph pixel_inverse --out NEW

The other graphs are copied as they are (their files, hashes and manifest entries unchanged), so a
bundle gains a new part without re-exporting — and without needing the checkpoints of — the rest.
The new graph is checked against torch (export/onnx_export.py parity, PARITY_REL_TOL), recorded in
the manifest with how it was trained, and stored as the bundle stores its graphs (fp16w storage when
the bundle's graphs are fp16w, export/precision.py store_fp16w).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

from diffren.runtime.io.formats import replace_dir

from .bundle import GRAPH_SOURCES, PARITY_REL_TOL, ExportError, _asdict
from .manifest import MANIFEST_NAME, graph_entry
from .onnx_export import export_graph, parity


def add_graph(bundle_dir, ckpt_dir, graph: str, out_dir, log=print) -> dict:
    """The bundle ``bundle_dir`` with ``graph`` (from its checkpoint in ``ckpt_dir``) added, written to
    ``out_dir`` (replaced atomically; it may be ``bundle_dir`` itself). Returns the new manifest."""
    from diffren.train.checkpoint import load_checkpoint

    if graph not in GRAPH_SOURCES:
        raise ExportError(f"unknown graph '{graph}' (one of {', '.join(GRAPH_SOURCES)})")
    ckpt_name, role = GRAPH_SOURCES[graph]
    bundle_dir, out_dir = Path(bundle_dir), Path(out_dir)
    manifest = json.loads((bundle_dir / MANIFEST_NAME).read_text())
    model, cfg, extra = load_checkpoint(ckpt_dir, ckpt_name)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        shutil.copytree(bundle_dir, tmp, dirs_exist_ok=True)
        old = manifest["graphs"].pop(graph, None)
        if old:  # a graph of that name is replaced: its files go
            for f in [old["file"], *[v["file"] for v in (old.get("variants") or {}).values()]]:
                (tmp / f).unlink(missing_ok=True)
        models = {role: model.eval()}
        path = export_graph(graph, models, tmp / f"{graph}.onnx")
        rec = parity(path, graph, models, shapes=((1, 2, None, None), (2, 3, None, None)))
        worst = max(r["rel_err"] for r in rec)
        log(f"{graph}: max relative |onnx − torch| {worst:.2g}")
        if not worst <= PARITY_REL_TOL:
            raise ExportError(f"{graph}: ONNX output differs from torch (relative {worst:.3g} > {PARITY_REL_TOL})")
        manifest["graphs"][graph] = graph_entry(path)
        from .precision import INT8_EXCLUDED

        if graph in INT8_EXCLUDED:  # kept float by design, as export records it (no int8 note at run time)
            manifest["graphs"][graph]["int8_excluded"] = INT8_EXCLUDED[graph]
        manifest.setdefault("training", {})[ckpt_name] = {"class": type(model).__name__, "config": _asdict(cfg),
                                                          **extra}
        manifest.setdefault("export_parity", {})[graph] = rec[0]
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1))
        if any(e.get("precision") == "fp16w" for g, e in manifest["graphs"].items() if g != graph):
            from .precision import store_fp16w

            manifest = store_fp16w(tmp, log=log)  # only the new graph is not fp16w yet
        replace_dir(tmp, out_dir)
        if graph == "pixel_inverse":
            log("pixel_inverse: the coverage threshold is the default until chosen for these weights: "
                f"python experiments/coverage_threshold.py SPLITS --bundle {out_dir} --set --out FILE")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffren.export.add_graph", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--graph", required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    add_graph(a.bundle, a.ckpt, a.graph, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
