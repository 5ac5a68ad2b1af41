"""The photographs' measurements (runtime/eval/photos.py): the pan's frame-to-frame change after undoing
the shift is 0 for the input itself and grows with what changes."""
from __future__ import annotations

import numpy as np

from diffren.runtime.eval.photos import pan_change, pan_frames, pan_normal_change_deg


def test_pan_change_is_zero_for_a_pure_shift_and_measures_what_changes():
    rng = np.random.default_rng(0)
    img = rng.random((240, 400, 3)).astype(np.float32)
    frames = np.stack(pan_frames(img, frames=5, step=6, size=(64, 96)))
    assert frames.shape == (5, 64, 96, 3)
    assert pan_change(frames, 6) == 0.0
    assert pan_change(frames, 5) > 0.1  # the wrong shift: content does not line up
    noisy = frames * (1 + 0.1 * rng.standard_normal(frames.shape).astype(np.float32))
    assert 0.05 < pan_change(noisy, 6) < 0.2  # 10 % multiplicative noise on uniform [0, 1) values
    n = np.zeros((5, 64, 96, 3), np.float32)
    n[..., 2] = 1.0
    assert pan_normal_change_deg(n, 6) == 0.0
    tilted = n.copy()
    tilted[1::2, ..., 0] = np.tan(np.radians(10.0))  # every other frame's normals tilted by 10°
    assert abs(pan_normal_change_deg(tilted, 6) - 10.0) < 1e-3


def test_markdown_reports_the_pans_buffers_where_measured():
    from diffren.runtime.eval.photos import _markdown

    res = {"options": [], "date": "2026-12-25", "bundle": "B", "photos": {"astronaut": {"mean_normal_y": 0.05,
                                                                                       "up_fraction": 0.03}},
           "pan": {"photo": "astronaut", "frames": 12, "step_px": 6, "relit_change": 0.041, "normal_change_deg": 0.61,
                   "input_change": 0.0}}
    old = _markdown(res)  # a record written before the buffers were measured still reads
    assert "**4.1 %**" in old and "no-metal" not in old
    res["pan"].update(relit_change_no_metal=0.029, metallic_mean=0.48,
                      buffer_change={"albedo": 0.0066, "roughness": 0.0045, "metallic": 0.0054})
    new = _markdown(res)
    assert "albedo 0.66 %" in new and "metallic 0.54 %" in new and "`--no-metal` the frames change by 2.9 %" in new
