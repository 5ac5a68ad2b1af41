"""The pipelines as numbered steps (runtime/pipelines/): options dataclasses validated when made, output
dataclasses carrying buffers, the post-stages' records and the call's timings, the post-stages as
``stage(buffers, ctx) -> (buffers, record)``, the clip pipelines the CLI calls, and a thin CLI."""
from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import make_clip
from diffren.runtime.errors import DiffrenError, OptionsError
from diffren.runtime.io.formats import Camera, read_clip, read_exr
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.pipelines.decompose import DecomposeOptions, DecomposeOutput
from diffren.runtime.pipelines.relight import RelightOptions, RelightOutput
from diffren.runtime.pipelines.render import RenderOptions
from diffren.runtime.pipelines.renderer import DEFAULT_QUALITY, QUALITY_PRESETS, Renderer
from diffren.runtime.stages.albedo_gain import AlbedoGainStage, SourceLight
from diffren.runtime.stages.base import StageContext, split_alpha
from diffren.runtime.timing import StageTimer

ROOT = Path(__file__).resolve().parents[1]
F, H, W = 3, 32, 32


@pytest.fixture(scope="module")
def renderer(bundle_dir, ort_cache_dir):
    return Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))


def _rgb(seed=0):
    return (np.random.default_rng(seed).random((F, H, W, 3)) * 2).astype(np.float32)


def _still_cameras():
    return [Camera(40.0, np.eye(4)) for _ in range(F)]


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize("bad, match", [
    (dict(ensemble="flip"), "ensemble must be one of auto, none, mirror"),
    (dict(refine="sharpen"), "refine must be one of"),
    (dict(materials="yes"), "materials must be one of"),
    (dict(level_floor="on"), "level_floor must be one of"),
    (dict(static_scene="maybe"), "static_scene must be one of"),
    (dict(albedo_gain="on"), "albedo_gain must be one of"),
    (dict(buffers=("albedo", "specular")), "unknown G-buffer 'specular'"),
    (dict(sampler="ddim"), "ddim"),
    (dict(steps=0), "steps must be ≥ 1"),
    (dict(constants={"roughness": 2}), "in \\[0, 1\\]"),
])
def test_decompose_options_are_validated_when_made(bad, match):
    with pytest.raises(DiffrenError, match=match):
        DecomposeOptions(**bad)


def test_options_derived_values_and_the_other_jobs():
    o = DecomposeOptions(buffers=("depth", "albedo", "depth"), constants={"albedo": 0.5}, det=True, steps=0)
    assert o.buffers == ("depth", "albedo") and o.sampled == ["depth"] and o.known["albedo"].tolist() == [0.5] * 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.steps = 3
    with pytest.raises(DiffrenError, match="steps must be"):
        RenderOptions(steps=0)
    with pytest.raises(DiffrenError, match="relight decomposes every G-buffer"):
        RelightOptions(DecomposeOptions(buffers=("albedo",)))
    from diffren.runtime.shading.envcontrols import LightOptions

    with pytest.raises(OptionsError, match="\\[-360, 360\\]"):
        LightOptions(rotate=(1e20, 0.0))
    with pytest.raises(OptionsError, match="\\[-360, 360\\]"):
        LightOptions(spin=float("nan"))
    from diffren.runtime.outputs.write import OutputOptions

    with pytest.raises(OptionsError, match="would write nothing"):
        OutputOptions(Path("x"), preview="none", exr=False)


# --------------------------------------------------------------------------- outputs and records


def test_run_decompose_output_carries_buffers_records_and_timings(renderer):
    rgb, cams = _rgb(), _still_cameras()
    opts = DecomposeOptions(det=True, static_scene="on")
    renderer.reset_timings()
    renderer.decompose(rgb, det=True, cameras=cams)  # an earlier call: not in the output's timings
    n0 = len(renderer.timings)
    out = renderer.run_decompose(rgb, opts, cameras=cams)
    # the options it ran with: these, with "auto" resolved to the estimator this bundle has (the latent one) and
    # the ensemble it gets (one pass)
    assert isinstance(out, DecomposeOutput) and out.options == dataclasses.replace(opts, estimator="latent",
                                                                                   ensemble="none")
    want = renderer.decompose(rgb, det=True, cameras=cams, static_scene="on")
    assert list(out.buffers) == list(want) and all(out.buffers[b].tobytes() == want[b].tobytes() for b in want)
    assert out.timings == renderer.timings[n0:n0 + len(out.timings)] and out.timings[0][0] == "encode rgb"
    assert {"temporal filter", "static scene", "level floor", "edge refinement"} <= {s for s, _ in out.timings}
    # the stages that ran, each with its record; clip.json's entries in clip.json's order
    assert set(out.records) == {"temporal_filter", "static_scene", "level_floor"}
    rec = out.records_json()
    assert list(rec) == ["temporal_filter", "static_scene", "level_floor"] and len(rec["level_floor"]["turn_deg"]) == F
    assert rec["static_scene"]["still_pixels"] == round(out.records["static_scene"].still_fraction, 4)
    # the legacy attributes say the same
    assert renderer.decomposer.static_fraction == out.records["static_scene"].still_fraction
    assert renderer.decomposer.floor_turns == out.records["level_floor"].turns and not renderer.decomposer.head_ran
    light = SourceLight((np.random.default_rng(2).random((8, 16, 3)) * 3).astype(np.float32))
    gained = renderer.run_decompose(rgb, DecomposeOptions(det=True, albedo_gain="auto"), cameras=cams, light=light)
    assert gained.records["albedo_gain"].light == "the clip's own env map" and renderer.albedo_gains is not None
    assert list(gained.records_json()) == ["temporal_filter", "static_scene", "albedo_gain", "level_floor"]


def test_run_relight_output(renderer):
    rgb, env = _rgb(1), (np.random.default_rng(3).random((8, 16, 3)) * 3).astype(np.float32)
    opts = RelightOptions(DecomposeOptions(steps=2, seed=1), RenderOptions(steps=2, seed=1))
    out = renderer.run_relight(rgb, env, opts)
    assert isinstance(out, RelightOutput)
    want, gb = renderer.relight(rgb, env, None, None, steps=2, seed=1)
    assert out.rgb.tobytes() == want.tobytes() and set(out.gbuffers) == set(gb)
    names = [s for s, _ in out.timings]
    assert names.index("encode rgb") < names.index("render: sampling") and set(out.records) == {"temporal_filter"}


def test_post_stages_take_buffers_and_a_context(renderer):
    """Every post-stage is ``stage(buffers, ctx) -> (buffers, record)``: the input dict left as it was, a
    record (with its clip.json key) where it ran, the buffers untouched and None where it did not."""
    rgb = _rgb(4)
    est = renderer.decompose(rgb, det=True, refine="none", level_floor="off", static_scene="off")
    buffers = dict(est)
    keys = {b: v.tobytes() for b, v in buffers.items()}
    light = SourceLight((np.random.default_rng(5).random((8, 16, 3)) * 3).astype(np.float32))
    stages = renderer.decomposer.post_stages() + [AlbedoGainStage(renderer.gain)]
    on = dict(ensemble="mirror", materials="none", temporal="flow", refine="edges", level_floor="auto",
              static_scene="on", albedo_gain="env")
    off = dict(ensemble="none", materials="none", temporal="off", refine="none", level_floor="off",
               static_scene="off", albedo_gain="none")
    for modes, ran in ((on, True), (off, False)):
        ctx = StageContext(rgb, DecomposeOptions(det=True, **modes), StageTimer(), _still_cameras(),
                           estimate=lambda x, a, h=None: split_alpha(renderer.decompose(x, det=True, refine="none")),
                           frames=rgb, light=light)
        for stage in stages:
            out, rec = stage(buffers, ctx)
            assert {b: v.tobytes() for b, v in buffers.items()} == keys  # the input as it was
            assert set(out) == set(buffers)
            if not ran:
                assert out is buffers and rec is None
            elif rec is not None:
                assert rec.key == stage.key and rec.to_json()
        assert [s for s, _ in ctx.timer.records] == ([] if not ran else ["mirror ensemble", "temporal filter",
                                                                         "edge refinement", "level floor",
                                                                         "static scene", "albedo gain"])


# --------------------------------------------------------------------------- clip pipelines and the CLI


def test_clip_pipeline_output_is_what_the_cli_writes(capsys, tmp_path, bundle_dir, ort_cache_dir):
    """``decompose_clip`` → ``write_output`` writes what ``diffren decompose`` writes (the CLI only builds the
    job and writes its output object); the output holds the provenance and the post-stages' records."""
    from diffren.runtime import cli
    from diffren.runtime.io.inputs import InputOptions
    from diffren.runtime.outputs.write import OutputOptions, write_output
    from diffren.runtime.pipelines.clips import ClipOutput, DecomposeJob, decompose_clip

    clip = make_clip(tmp_path / "clip", frames=2, alpha=True)
    assert cli.main(["decompose", str(clip), "--out", str(tmp_path / "cli"), "--bundle", str(bundle_dir), "--det",
                     "--ort-cache", str(ort_cache_dir)]) == 0
    r = Renderer(load_bundle(bundle_dir, cache_dir=ort_cache_dir))
    steps = QUALITY_PRESETS[DEFAULT_QUALITY].steps  # the CLI's default sampling, recorded with det. too
    out = decompose_clip(r, DecomposeJob(InputOptions(clip), DecomposeOptions(steps=steps, det=True)))
    assert isinstance(out, ClipOutput) and out.command == "decompose" and "level_floor" in out.records
    prov = out.clip.meta["diffren"]
    assert prov["command"] == "decompose" and prov["level_floor"] == out.records["level_floor"].to_json()
    assert out.timings and out.summary.startswith("(albedo, normal")
    write_output(out, OutputOptions(tmp_path / "api"))
    for f in ("frame_0000.exr", "frame_0001.exr"):
        assert read_exr(tmp_path / "api" / f).keys() == read_exr(tmp_path / "cli" / f).keys()
        assert (tmp_path / "api" / f).read_bytes() == (tmp_path / "cli" / f).read_bytes()
    a = json.loads((tmp_path / "api" / "clip.json").read_text())["diffren"]
    b = json.loads((tmp_path / "cli" / "clip.json").read_text())["diffren"]
    assert {k: v for k, v in a.items() if k != "bundle"} == {k: v for k, v in b.items() if k != "bundle"}
    assert read_clip(tmp_path / "api").buffers.keys() == read_clip(tmp_path / "cli").buffers.keys()


def test_the_cli_holds_no_pipeline_work():
    """runtime/cli.py parses, builds options, calls one pipeline and writes its output: no numpy, and no
    call into the renderer's work (decompose, render, relight, encodings, post-stages)."""
    tree = ast.parse((ROOT / "runtime" / "cli.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not {m for m in imported if m and m.split(".")[0] == "numpy"}
    work = {"decompose", "render", "relight", "run_decompose", "run_render", "run_relight", "encode_gbuffers",
            "encode_env", "gain", "read_clip", "read_footage_lr", "write_clip", "write_upsampled", "replace_dir"}
    calls = {n.func.attr for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    calls |= {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert not calls & work, calls & work
