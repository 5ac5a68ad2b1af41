"""Data-parallel denoiser training under torchrun (gloo on CPU), and the CUDA training script.

Two ranks train the tiny forward model (UNet and env encoder both in DDP) for a few steps
on the tiny latent cache of tests/test_train.py. The test hook ``DIFFREN_RANK_DUMP`` makes
every rank save its final raw weights and its own per-step losses, so the test can see that
the ranks drew different data yet ended with identical weights (gradients were all-reduced),
that those are the weights rank 0 checkpointed, and that the log holds the ranks' mean loss.
"""
import csv
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
dist = pytest.importorskip("torch.distributed")

from test_train import ckpt, data_dir, image_cache  # noqa: E402,F401  (module fixtures, reused)

REPO = Path(__file__).resolve().parents[1]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def latents(ckpt, image_cache):  # noqa: F811
    from diffren.train.train_vae import build_latents

    return build_latents(image_cache, ckpt, progress=False).path


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="needs torch.distributed + gloo")
def test_two_ranks_train_one_model(latents, tmp_path):
    from safetensors.torch import load_file

    out, dump = tmp_path / "out", tmp_path / "dump"
    dump.mkdir()
    env = {**os.environ, "DIFFREN_RANK_DUMP": str(dump), "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "diffren.train.cli", "forward", "--data", str(latents), "--out", str(out), "--small", "--frames", "3",
           "--batch", "2", "--steps", "4", "--ckpt-every", "2", "--log-every", "1", "--threads", "1", "--no-progress"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    summaries = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1 and summaries[0]["rank"] == 0 and summaries[0]["world_size"] == 2  # rank 0 reports

    # one checkpoint, written once (no temporary files left by a second writer)
    assert sorted(p.name for p in out.iterdir()) == ["env_encoder.json", "env_encoder.safetensors", "forward.json",
                                                      "forward.log.csv", "forward.safetensors", "forward.state.pt"]
    ex = json.loads((out / "forward.json").read_text())["extra"]
    assert ex["step"] == 4 and ex["world_size"] == 2
    rows = _rows(out / "forward.log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]

    d0, d1 = (torch.load(dump / f"rank{i}.pt", weights_only=True) for i in (0, 1))
    # each rank drew its own batches and noise ...
    assert not np.allclose(d0["losses"], d1["losses"])
    # ... the log holds their mean ...
    np.testing.assert_allclose([float(r["loss"]) for r in rows], np.mean([d0["losses"], d1["losses"]], axis=0),
                               rtol=1e-5)
    # ... and both ended with the same weights, the ones rank 0 saved
    st = torch.load(out / "forward.state.pt", weights_only=True)
    assert st["step"] == 4 and len(st["ranks"]) == 2
    for part in ("model", "env_model"):
        assert d0[part].keys() == d1[part].keys() == st[part].keys()
        for k in d0[part]:
            assert torch.equal(d0[part][k], d1[part][k]), (part, k)
            assert torch.equal(d0[part][k], st[part][k]), (part, k)
    saved = load_file(str(out / "forward.safetensors"))
    for k, v in d0["ema"].items():
        assert torch.equal(v, saved[k]) and torch.equal(v, d1["ema"][k]), k

    # a single process resumes the two-rank run (rank 0's streams) and continues the log
    from diffren.train.cli import main as train_main

    assert train_main(["forward", "--data", str(latents), "--out", str(out), "--small", "--frames", "3",
                       "--batch", "2", "--steps", "5", "--log-every", "1", "--no-progress"]) == 0
    assert json.loads((out / "forward.json").read_text())["extra"]["world_size"] == 1
    assert [int(r["step"]) for r in _rows(out / "forward.log.csv")] == [1, 2, 3, 4, 5]


def test_distributed_helpers_single_process(monkeypatch):
    from diffren.runtime.errors import DiffrenError
    from diffren.train import distributed as DI

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    d = DI.setup("cpu")
    assert (d.rank, d.world, d.is_main, d.distributed) == (0, 1, True, False) and d.device.type == "cpu"
    m = torch.nn.Linear(2, 2)
    assert DI.wrap(m, d) is m and DI.mean_scalar(torch.tensor(2.5), d) == 2.5 and DI.gather_objects(7, d) == [7]
    DI.barrier(d)
    DI.cleanup(d)
    if not torch.cuda.is_available():
        with pytest.raises(DiffrenError, match="torch.cuda is unavailable"):
            DI.setup("cuda")


# --------------------------------------------------------------------------- scripts/train_cuda.sh


def _script_commands(text: str) -> list[list[str]]:
    """The `torchrun ... -m diffren.train.cli MODE ARGS` commands of the script (continuation lines joined)."""
    joined = re.sub(r"\\\n", " ", text)
    cmds = []
    for line in joined.splitlines():
        line = line.split(" #")[0].strip()
        if "-m diffren.train.cli" in line:
            cmds.append(shlex.split(line.split("-m diffren.train.cli", 1)[1].split("||")[0].split("&&")[0]))
    return cmds


def test_train_cuda_script_parses_and_uses_existing_flags(capsys):
    from diffren.train.cli import _parser

    script = REPO / "scripts" / "train_cuda.sh"
    r = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = script.read_text()
    assert "torchrun --standalone --nproc_per_node \"$NGPU\"" in text and "NGPU=${NGPU:-1}" in text
    assert "PRECISION=${PRECISION:-bf16}" in text
    cmds = _script_commands(text)
    modes = [c[0] for c in cmds]
    assert "forward" in modes and "inverse-det" in modes, modes
    sub = {a.dest: a for a in _parser()._actions if a.dest == "cmd"}["cmd"].choices
    for c in cmds:
        mode, flags = c[0], {t for t in c[1:] if t.startswith("--")}
        helptext = sub[mode].format_help()
        known = set(re.findall(r"--[a-z][a-z0-9-]*", helptext))
        assert flags <= known, (mode, flags - known)
        assert {"--device", "--precision", "--frames-mix"} <= flags, (mode, flags)
        assert c[c.index("--device") + 1] == "cuda" and c[c.index("--precision") + 1] == "$PRECISION"
