"""Writing ``diffren demo``'s output (runtime/pipelines/demo.py ``DemoOutput``): ``decomposed/`` and one
``relit_<i>_<env>/`` clip directory each with its previews, the contact sheets ``decomposition.png`` and
``relighting.png``, ``demo.json`` and the gallery ``index.html``, assembled in a temporary sibling and
renamed into place (an earlier demo output there is replaced only with ``overwrite``, checked before any
work by runtime/outputs/write.py ``check_output``)."""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from diffren.runtime.io.formats import Clip, replace_dir, write_clip


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label).strip("_")


def write_demo(output, out: Path) -> Path:
    """Write ``output`` (a ``DemoOutput``) to the directory ``out`` (module docstring)."""
    from diffren.runtime.outputs import gallery
    from diffren.runtime.outputs.preview import buffer_rows, contact_sheet, write_png
    from diffren.runtime.outputs.previews import write_previews

    out = Path(out)
    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    clip, gb, fps = output.clip, output.gbuffers, output.clip.fps
    timings = output.timings
    try:
        inp = [("input", "rgb", clip.buffers["rgb"])]
        meta = {"diffren": {**output.provenance, "previews": "previews.json"}}
        write_clip(tmp / "decomposed", Clip(gb, clip.cameras, fps, meta=meta))
        write_previews(tmp / "decomposed", inp + buffer_rows(gb), fps)
        sections = [gallery.section(tmp, "decomposed", "decomposition", images=["decomposition.png"],
                                    timings=[(s, t) for s, t in timings if not s.startswith("[")])]
        for i, (label, env, rot, rgb) in enumerate(output.relit):
            name = f"relit_{i}_{_slug(label)}"
            meta = {"diffren": {**output.provenance, "env": label, "previews": "previews.json"}}
            write_clip(tmp / name, Clip({"rgb": rgb}, clip.cameras, fps, env=env, env_to_world=rot, meta=meta))
            write_previews(tmp / name, inp + [(f"relit: {label}", "rgb", rgb)], fps)
            sections.append(gallery.section(tmp, name, f"relit: {label}", images=["relighting.png"],
                                            timings=[(s, t) for s, t in timings if s.startswith(f"[{label}] ")]))
        write_png(tmp / "decomposition.png", contact_sheet(inp + buffer_rows(gb)))
        write_png(tmp / "relighting.png",
                  contact_sheet(inp + [(f"relit: {lab}", "rgb", rgb) for lab, _, _, rgb in output.relit]))
        summary = {**output.summary(), "gallery": gallery.INDEX}
        (tmp / "demo.json").write_text(json.dumps(summary, indent=1))
        gallery.write_gallery(tmp, "diffren demo", sections,
                              summary={k: v for k, v in summary.items() if k != "timings_s"}, timings=timings)
        replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


__all__ = ("write_demo",)
