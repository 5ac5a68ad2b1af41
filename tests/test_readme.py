"""The README's Python example runs as written: the first ```python block of README.md, run from the
repository root in a fresh process (with the shipped bundle and sample clip)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _python_example() -> str | None:
    readme = ROOT / "README.md"
    if not readme.is_file():
        return None
    m = re.search(r"^```python[ \t]*\n(.*?)^```", readme.read_text(encoding="utf-8"), re.DOTALL | re.MULTILINE)
    return m.group(1) if m else None


def test_readme_python_example_runs():
    code = _python_example()
    if code is None:
        pytest.skip("README.md has no ```python block (the Python API example) to run")
    # what the example leaves behind, where it names it: relit frames of the clip's size, finite
    check = ("\nimport numpy as _np\n"
             "if 'relit' in dir() and 'clip' in dir():\n"
             "    assert _np.shape(relit) == clip.buffers['rgb'].shape, _np.shape(relit)\n"
             "    assert _np.all(_np.isfinite(relit))\n")
    r = subprocess.run([sys.executable, "-c", code + check], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"README's Python example failed:\n{code}\n{r.stderr[-3000:]}"
