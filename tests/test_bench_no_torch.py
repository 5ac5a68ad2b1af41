"""``diffren bench`` without torch (and without onnx): torch is optional for the bench, only
its torch eager row needs it; onnx (the [train] extra) only its FLOP counts, true-fp16 row
and torch row. Each check runs in a child Python where ``sys.modules[name] = None`` makes
``import name`` raise ImportError, as on a base install."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import make_clip

ROOT = Path(__file__).resolve().parents[1]


def _run_without(blocked: tuple[str, ...], code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    prelude = "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in blocked)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    return subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_bench_help_without_torch_or_onnx():
    """``diffren bench --help`` dispatches (runtime/cli.py imports export.bench) and prints its usage."""
    p = _run_without(("torch", "onnx"), """
        from diffren.runtime.cli import main
        sys.exit(main(["bench", "--help"]))
    """)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "usage: diffren bench" in p.stdout and "--no-torch" in p.stdout
    assert "training extras" not in p.stderr


def _torch_installed() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.parametrize("blocked", [("torch",), ("torch", "onnx"), ("onnx",)], ids="-".join)
def test_bench_step_without_torch(blocked, bundle_dir, tmp_path):
    """The denoiser-step section with the torch comparison asked for: the torch row is left out
    with a note naming what is missing, onnxruntime is still measured."""
    if blocked == ("onnx",) and not _torch_installed():
        pytest.skip("torch is not installed: the onnx-only case is the torch case")
    clip = make_clip(tmp_path / "clip", seed=3, alpha=True)
    p = _run_without(blocked, f"""
        import json
        from diffren.runtime.io.formats import read_clip
        from diffren.export.bench import bench_step, record_step_feeds

        c = read_clip({str(clip)!r})
        case = {{"bufs": dict(c.buffers), "env": c.env, "cams": c.cameras, "e2w": c.env_to_world}}
        feeds = record_step_feeds({str(bundle_dir)!r}, case, 1, 0)
        res = bench_step({str(bundle_dir)!r}, feeds, ["fp32"], 1, 1, True, False, log=lambda *a: None)
        print("RESULT", json.dumps({{"torch": res["torch"], "flops": res["flops"] is not None,
                                    "ort": sorted(res["ort"]), "notes": res["notes"]}}))
    """)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    r = json.loads(p.stdout.split("RESULT", 1)[1])
    assert r["torch"] is None and r["ort"] == ["fp32"]
    torch_notes = [n for n in r["notes"] if n.startswith("torch eager")]
    if "torch" in blocked:
        assert torch_notes == ["torch eager skipped: torch is not installed"], r["notes"]
    else:
        assert torch_notes == ["torch eager skipped: the onnx package is not installed (it reads the graph)"], r["notes"]
    if "onnx" in blocked:
        assert not r["flops"] and "FLOP count skipped: the onnx package is not installed" in r["notes"]
