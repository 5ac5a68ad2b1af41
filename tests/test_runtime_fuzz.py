"""Fuzzing the readers a user's files go through (runtime/formats.py) with hypothesis.

Random bytes and random truncations of a valid EXR, random ``clip.json`` contents: the
readers must raise :class:`ClipError` (which the CLI prints as one line) or return
correct data — never another exception type, never hang (each example runs under a
10 s alarm). Kept small (50 examples each) for the 2-core machine.
"""
from __future__ import annotations

import json
import shutil
import sys
import signal
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from conftest import make_clip
from diffren.runtime.errors import ClipError
from diffren.runtime.io.formats import read_clip, read_env, read_exr, write_exr

FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@contextmanager
def no_hang(seconds: int = 10):
    def boom(signum, frame):
        raise TimeoutError(f"reader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def valid_exr(work):
    p = work / "valid.exr"
    rng = np.random.default_rng(0)
    write_exr(p, {"R": rng.random((20, 12)), "G": rng.random((20, 12)), "B": rng.random((20, 12)),
                  "albedo.R": rng.random((20, 12))}, half={"albedo.R"})
    return p


@pytest.fixture(scope="module")
def valid_clip(work):
    return make_clip(work / "clip", frames=2)


def _expect_clip_error_or(fn, check_ok):
    try:
        with no_hang():
            result = fn()
    except ClipError as e:
        assert str(e).strip(), "an empty error message"
        return
    check_ok(result)


@FUZZ
@given(data=st.binary(min_size=0, max_size=4096))
def test_random_bytes_are_a_clip_error(work, data):
    with tempfile.TemporaryDirectory(dir=work) as d:
        p = Path(d) / "frame_0000.exr"
        p.write_bytes(data)
        _expect_clip_error_or(lambda: read_exr(p), lambda r: pytest.fail(f"random bytes read as an EXR: {sorted(r)}"))
        env = Path(d) / "env.exr"
        env.write_bytes(data)
        _expect_clip_error_or(lambda: read_env(env), lambda r: pytest.fail("random bytes read as an env map"))


@FUZZ
@given(frac=st.floats(min_value=0.0, max_value=1.0, exclude_max=True), flip=st.booleans())
def test_truncated_or_flipped_exr(work, valid_exr, frac, flip):
    """A prefix of a valid EXR (optionally with one byte flipped) is a ClipError, or reads back exactly."""
    data = bytearray(valid_exr.read_bytes())
    ref = read_exr(valid_exr)
    n = int(frac * len(data))
    data = data[:n] if not flip else data
    if flip and len(data):
        data[n % len(data)] ^= 0xFF
    with tempfile.TemporaryDirectory(dir=work) as d:
        p = Path(d) / "f.exr"
        p.write_bytes(bytes(data))

        def same_as_ref(r):
            if not flip:
                assert set(r) == set(ref) and all(np.array_equal(r[k], ref[k]) for k in ref)
            else:  # a flipped byte may land in pixel data: the result must still be well-formed
                assert all(v.ndim == 2 and v.dtype == np.float32 for v in r.values())

        _expect_clip_error_or(lambda: read_exr(p), same_as_ref)


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-10**12, 10**12) | st.floats(allow_nan=True)
                     | st.text(max_size=12), lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c,
                                                                                                max_size=4),
                     max_leaves=12)
_KEYS = ["format", "width", "height", "frames", "fps", "cameras", "env", "env_to_world"]


@FUZZ
@given(raw=st.binary(max_size=256) | st.text(max_size=64).map(str.encode))
def test_random_clip_json_bytes_are_a_clip_error(work, valid_clip, raw):
    with tempfile.TemporaryDirectory(dir=work) as d:
        c = Path(d) / "clip"
        shutil.copytree(valid_clip, c)
        (c / "clip.json").write_bytes(raw)
        _expect_clip_error_or(lambda: read_clip(c), lambda clip: pytest.fail(f"{raw!r} read as a clip"))


# ExceptionGroup is a builtin from Python 3.11 on; requires-python admits 3.10
_UNCHECKED = (TypeError, ValueError, AttributeError, OverflowError) + (
    (ExceptionGroup,) if sys.version_info >= (3, 11) else ())  # noqa: F821


@FUZZ
@given(changes=st.dictionaries(st.sampled_from(_KEYS), _JSON, min_size=1, max_size=4))
@example(changes={"env": [None]})  # the failures found so far, replayed every run
@example(changes={"cameras": [None]})
@example(changes={"cameras": 1.5})
@example(changes={"cameras": [{"fov_y_deg": "x"}]})
@example(changes={"fps": ""})
@example(changes={"fps": None})
@example(changes={"env_to_world": [{}, []]})
@example(changes={"frames": float("inf")})
def test_random_clip_json_values_are_a_clip_error(work, valid_clip, changes):
    """clip.json with random JSON values for its keys: ClipError, or a consistent clip."""
    with tempfile.TemporaryDirectory(dir=work) as d:
        c = Path(d) / "clip"
        shutil.copytree(valid_clip, c)
        meta = json.loads((c / "clip.json").read_text())
        meta.update(changes)
        (c / "clip.json").write_text(json.dumps(meta))

        def consistent(clip):
            assert clip.frames >= 1 and len(clip.cameras) == clip.frames
            assert all(np.all(np.isfinite(v)) for v in clip.buffers.values())

        _expect_clip_error_or(lambda: read_clip(c), consistent)
