"""The full-resolution inverse network (train/pixel_inverse.py) and its conventions
(runtime/pixel_inverse.py): input layout, exposure invariance, the per-frame variant, the hint's zero
start, output decoding."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.pixel_inverse import (IN, INPUT_CHANNELS, OUT, OUTPUT_CHANNELS, decode_outputs,
                                           network_inputs)

torch = pytest.importorskip("torch")

from diffren.train.pixel_inverse import PixelInverseConfig, PixelInverseNet, activate  # noqa: E402

SMALL = PixelInverseConfig(widths=(8, 16, 16, 32, 32), enc_blocks=(1, 1, 1, 1, 1), dec_blocks=(1, 1, 1, 1, 1),
                           head_channels=8)


def _frames(F=3, H=32, W=48, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((F, H, W, 3)) ** 3 * 4).astype(np.float32)


def test_inputs_layout_and_exposure_invariance():
    rgb = _frames()
    x = network_inputs(rgb, np.array([30.0, 40.0, 60.0]))
    assert x.shape == (3, INPUT_CHANNELS, 32, 48) and x.dtype == np.float32
    rays = x[:, IN["rays"]]
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    assert (rays[:, 2] < 0).all()  # OpenGL: looking down −z
    # a wider field of view spreads the rays further from the axis
    assert np.abs(rays[2, 0]).max() > np.abs(rays[0, 0]).max()
    assert not x[:, IN["hint_depth"]].any() and not x[:, IN["hint_confidence"]].any()
    for k in (1e-3, 7.0, 1e4):
        np.testing.assert_allclose(network_inputs(rgb * k, np.full(3, 40.0)), network_inputs(rgb, np.full(3, 40.0)),
                                   atol=2e-5)
    with pytest.raises(ValueError):
        network_inputs(rgb, np.full(3, 40.0), hint_depth=np.zeros((3, 32, 48)))


def test_network_shapes_per_frame_variant_and_temporal_mixing():
    torch.manual_seed(0)
    net = PixelInverseNet(SMALL).eval()
    x = torch.from_numpy(network_inputs(_frames(4), np.full(4, 40.0)))
    with torch.no_grad():
        y = net(x, 2)  # two clips of two frames
        assert y.shape == (4, OUTPUT_CHANNELS, 32, 48)
        single = torch.cat([net(x[i:i + 1], 1) for i in range(4)])
        np.testing.assert_allclose(net(x, 1).numpy(), single.numpy(), atol=1e-5)  # F = 1: frame by frame
        # frames of one clip see each other; frames of another clip do not
        x2 = x.clone()
        x2[1] = x2[1] * 0.5
        y2 = net(x2, 2)
        assert (y2[0] - y[0]).abs().max() > 1e-6
        np.testing.assert_allclose(y2[2:].numpy(), y[2:].numpy(), atol=1e-6)


def test_hint_channels_start_at_zero():
    net = PixelInverseNet(SMALL).eval()
    x = torch.from_numpy(network_inputs(_frames(2), np.full(2, 40.0)))
    x_h = x.clone()
    x_h[:, IN["hint_depth"]] = torch.randn_like(x_h[:, IN["hint_depth"]])
    x_h[:, IN["hint_confidence"]] = 1.0
    with torch.no_grad():
        np.testing.assert_array_equal(net(x, 2).numpy(), net(x_h, 2).numpy())


def test_decode_outputs_numpy_matches_torch_activation():
    rng = np.random.default_rng(1)
    raw = rng.normal(size=(2, OUTPUT_CHANNELS, 16, 16)).astype(np.float32) * 3
    b = decode_outputs(raw)
    t = activate(torch.from_numpy(raw))
    assert np.allclose(np.linalg.norm(b["normal"], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(b["normal"], t["normal"].permute(0, 2, 3, 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(b["roughness"], t["roughness"].permute(0, 2, 3, 1).numpy(), atol=1e-6)
    np.testing.assert_allclose(b["metallic"], torch.sigmoid(t["metallic_logit"]).permute(0, 2, 3, 1).numpy(),
                               atol=1e-6)
    assert ((b["albedo"] >= 0) & (b["albedo"] <= 1)).all()
    med = np.median(np.log(b["depth"]).reshape(2, -1), axis=1)  # depth relative to its median
    np.testing.assert_allclose(med, 0.0, atol=1e-5)
    # depth: a per-frame shift of the log depth changes nothing
    raw2 = raw.copy()
    raw2[:, OUT["depth"]] += 3.0
    np.testing.assert_allclose(decode_outputs(raw2)["depth"], b["depth"], rtol=1e-5)
