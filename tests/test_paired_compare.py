"""experiments/paired_compare.py: a candidate against a base (the shipped bundle, another network), clip by clip."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

spec = importlib.util.spec_from_file_location(
    "paired_compare", Path(__file__).resolve().parents[1] / "experiments" / "paired_compare.py")
pc = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pc)


def _run(names, **figs):
    return {"per_clip": {"names": names, **{k: list(map(float, v)) for k, v in figs.items()}}}


def test_a_shift_beyond_two_standard_errors_is_told_apart_and_noise_is_not(tmp_path):
    rng = np.random.default_rng(0)
    names = [f"clip_{k:05d}" for k in range(30)]
    base_n, base_r = rng.uniform(15, 35, 30), rng.uniform(18, 26, 30)
    noise = rng.normal(0, 1.0, 30)
    base = {"pixel:split": _run(names, normal_object_deg=base_n, relight_psnr=base_r)}
    # normals 2° lower on every clip (with clip noise of 1°: SE ≈ 0.18), relight only the noise
    cand = {"pixel:split": _run(names, normal_object_deg=base_n - 2 + noise, relight_psnr=base_r + noise - noise.mean())}
    m, se, n = pc.paired(base["pixel:split"], cand["pixel:split"], "normal_object_deg")
    assert n == 30 and abs(m - (-2 + noise.mean())) < 1e-9
    assert abs(se - np.std(noise, ddof=1) / np.sqrt(30)) < 1e-9
    assert pc.verdict(m, se, higher_better=False) == "better"
    assert pc.verdict(-m, se, higher_better=False) == "worse"
    r, rse, _ = pc.paired(base["pixel:split"], cand["pixel:split"], "relight_psnr")
    assert pc.verdict(r, rse, higher_better=True) == "–"
    (tmp_path / "b.json").write_text(json.dumps(base))
    (tmp_path / "c.json").write_text(json.dumps(cand))
    assert pc.main(["--base", str(tmp_path / "b.json"), "--candidate", str(tmp_path / "c.json"),
                    "--out", str(tmp_path / "p.md")]) == 0
    row = [l for l in (tmp_path / "p.md").read_text().splitlines() if l.startswith("| pixel:split |")][0]
    assert "better" in row and row.count("n/a") == len(pc.FIGURES) - 2
