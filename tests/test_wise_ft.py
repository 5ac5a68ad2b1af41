"""train/wise_ft.py: a fine-tune interpolated with its starting point, through the CLI."""
from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from diffren.train.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from diffren.train.guided_decoder import GuidedDecoder, small_config  # noqa: E402


def _ckpt(path, seed, config=None):
    torch.manual_seed(seed)
    config = config or small_config()
    m = GuidedDecoder(config)
    for p in m.parameters():
        torch.nn.init.normal_(p, std=0.1)
    save_checkpoint(path, "guided_decoder", m, config, {"seed": seed})
    return m


def test_the_ends_are_the_checkpoints_and_the_middle_is_their_mean(tmp_path):
    from diffren.runtime.cli import main

    base, tuned = _ckpt(tmp_path / "base", 0), _ckpt(tmp_path / "tuned", 1)
    for a in (0.0, 0.25, 1.0):
        out = tmp_path / f"a{a}"
        assert main(["train", "wise-ft", "--base", str(tmp_path / "base"), "--tuned", str(tmp_path / "tuned"),
                     "--name", "guided_decoder", "--alpha", str(a), "--out", str(out)]) == 0
        m, _, extra = load_checkpoint(out, "guided_decoder")
        assert extra["wise_ft"]["alpha"] == a and extra["tuned_extra"]["seed"] == 1
        for k, v in m.state_dict().items():
            want = (1 - a) * base.state_dict()[k].double() + a * tuned.state_dict()[k].double()
            torch.testing.assert_close(v.double(), want, rtol=0, atol=1e-6)
    meta = json.loads((tmp_path / "a0.25" / "guided_decoder.json").read_text())
    assert meta["class"] == "GuidedDecoder"


def test_checkpoints_of_different_shape_or_an_alpha_outside_0_1_are_refused(tmp_path):
    from dataclasses import replace

    from diffren.runtime.errors import DiffrenError
    from diffren.train.wise_ft import wise_ft

    _ckpt(tmp_path / "base", 0)
    _ckpt(tmp_path / "other", 1, replace(small_config(), widths=tuple(2 * w for w in small_config().widths)))
    with pytest.raises(DiffrenError, match="class or configuration"):
        wise_ft(tmp_path / "base", tmp_path / "other", "guided_decoder", 0.5, tmp_path / "out")
    with pytest.raises(DiffrenError, match="alpha"):
        wise_ft(tmp_path / "base", tmp_path / "base", "guided_decoder", 1.5, tmp_path / "out")
