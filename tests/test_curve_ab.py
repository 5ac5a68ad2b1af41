"""experiments/curve_ab.py and train/curve_plot.py: two campaign lines' rows at the steps both scored, and the
picture of both curves."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location(
    "curve_ab", Path(__file__).resolve().parents[1] / "experiments" / "curve_ab.py")
ab = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ab)


def _write(path: Path, steps, offset: float, promoted=()) -> Path:
    rows = [{"step": s, "core_hours": 10 + s / 1000, "promoted": s in promoted,
             "video": {"normal_object_deg": 25 - s / 1000 + offset, "normal_all_deg": 20.0, "albedo_si_psnr": 20.5,
                       "relight_psnr": 21.0 + offset, "metallic_rmse": 0.2, "roughness_rmse": 0.25}} for s in steps]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_the_table_holds_the_shared_steps_of_both_lines_and_the_picture_both_curves(tmp_path):
    import cv2

    base = _write(tmp_path / "main.jsonl", (1000, 2000, 3000, 4000), 0.0)
    cand = _write(tmp_path / "branch.jsonl", (1000, 2000, 3000), -0.5, promoted=(3000,))
    out = tmp_path / "ab.md"
    assert ab.main(["--base", f"main={base}", "--candidate", f"zoom={cand}", "--from", "2000", "--out", str(out)]) == 0
    md = out.read_text()
    table = [line for line in md.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [line.split(" | ")[:2] for line in table] == [["| 2000", "main"], ["| 2000", "zoom"], ["| 3000", "main"],
                                                          ["| 3000", "zoom"]]  # 1000: before --from; 4000: one line
    assert "| 21.50 |" in table[3] and "| nan |" in table[3] and table[3].endswith("| yes |") and "![both curves](ab.png)" in md
    img = cv2.imread(str(tmp_path / "ab.png"))
    orange = (np.abs(img.astype(int) - (14, 127, 255)).sum(-1) < 60).sum()  # the second series' colour (BGR)
    blue = (np.abs(img.astype(int) - (180, 119, 31)).sum(-1) < 60).sum()
    assert orange > 50 and blue > 50


def test_lines_that_share_no_step_are_refused(tmp_path):
    base = _write(tmp_path / "main.jsonl", (1000,), 0.0)
    cand = _write(tmp_path / "branch.jsonl", (2000,), 0.0)
    with pytest.raises(SystemExit):
        ab.main(["--base", f"main={base}", "--candidate", f"b={cand}", "--from", "0", "--out", str(tmp_path / "x.md")])
