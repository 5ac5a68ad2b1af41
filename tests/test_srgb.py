"""The sRGB transfer (runtime/encodings.py) against colour-science's IEC 61966-2-1 implementation."""
from __future__ import annotations

import warnings

import numpy as np

from diffren.runtime.encodings import srgb_decode, srgb_encode

with warnings.catch_warnings():  # its import-time notice that matplotlib is missing
    warnings.simplefilter("ignore")
    import colour


def test_encode_matches_colour_science():
    x = np.concatenate([np.linspace(0, 0.01, 1001), np.random.default_rng(0).random(10000) * 1.5,
                        [0.0031308, 0.0031309, 1.0, 4.0]]).astype(np.float32)
    ref = np.asarray(colour.cctf_encoding(x.astype(np.float64), function="sRGB"))
    got = srgb_encode(x)
    assert got.dtype == np.float32
    assert np.abs(got - ref).max() < 3e-7 * max(1.0, float(ref.max()))
    np.testing.assert_array_equal(srgb_encode(-x), np.zeros_like(x))  # clipped at 0


def test_decode_matches_colour_science_and_inverts_encode():
    y = np.concatenate([np.linspace(0, 0.05, 1001), np.random.default_rng(1).random(10000)]).astype(np.float32)
    ref = np.asarray(colour.cctf_decoding(y.astype(np.float64), function="sRGB"))
    got = srgb_decode(y)
    assert got.dtype == np.float32 and np.abs(got - ref).max() < 3e-7
    np.testing.assert_allclose(srgb_decode(srgb_encode(y)), y, atol=1e-6)
    np.testing.assert_array_equal(srgb_decode(np.float32([-1.0, 2.0])), np.float32([0.0, 1.0]))
