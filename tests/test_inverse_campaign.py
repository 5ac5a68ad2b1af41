"""The inverse campaign (train/inverse_campaign.py): the footage transform, the losses, a short run that
scores, promotes, checkpoints and resumes where it stopped."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("mitsuba")

from diffren.runtime.encodings import srgb_decode  # noqa: E402
from diffren.train import inverse_campaign as C  # noqa: E402
from diffren.train.pixel_inverse import PixelInverseConfig  # noqa: E402


#: A network small enough for a test's few steps.
SMALL = PixelInverseConfig(widths=(8, 16, 16, 32, 32), enc_blocks=(1, 1, 1, 1, 1), dec_blocks=(1, 1, 1, 1, 1),
                           head_channels=8)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Three tiny version-3 clips (train) and two (tuning), 32², 2 frames."""
    from diffren.runtime.io.formats import write_clip
    from diffren.synth.cli import relit_scene
    from diffren.synth.layouts import make_scene_v3
    from diffren.synth.render import render_clip

    root = tmp_path_factory.mktemp("campaign")
    for split, seeds in (("train", (1, 2, 3)), ("tune", (101, 102))):
        for k, s in enumerate(seeds):
            desc = make_scene_v3(s, "v3", frames=2, env_height=16)
            write_clip(root / split / f"clip_{k:05d}", render_clip(desc, res=32, spp=2, aov_spp=2, threads=1))
            if split == "tune" and k == 0:  # one relit twin: the relighting score
                write_clip(root / split / f"clip_{k:05d}.relit",
                           render_clip(relit_scene(desc), res=32, spp=2, aov_spp=2, threads=1))
    return root


def test_footage_transform_is_linear_ldr_or_hdr():
    rng = np.random.default_rng(0)
    x = (np.random.default_rng(1).random((2, 16, 16, 3)) ** 2 * 3).astype(np.float32)
    grid = srgb_decode(np.arange(256, dtype=np.float32) / 255.0)
    ldr = 0
    for _ in range(12):
        y = C.footage_transform(x, rng)
        assert y.shape == x.shape and np.isfinite(y).all() and (y >= 0).all()
        on_grid = np.isin(y, grid).all()
        ldr += on_grid
        if on_grid:
            assert y.max() <= 1.0  # clipped like footage
    assert 0 < ldr < 12  # both paths are taken


def test_losses_are_zero_at_the_truth_and_positive_elsewhere(clips):
    pool = C.ClipPool(clips / "cache")
    assert pool.refresh(clips / "train", 10) == 3
    assert all(int(c["hint_version"]) == C.HINT_VERSION for c in pool.clips)  # the hint was looked for once
    x, t = C.make_batch(pool, np.random.default_rng(0), 2, 2)
    # raw outputs that decode to the targets
    eps = 1e-4
    a = torch.logit(C._srgb_t(t["albedo"]).clamp(eps, 1 - eps))
    raw = torch.cat([a, t["normal"], torch.log(t["depth"]), torch.logit(t["roughness"].clamp(eps, 1 - eps)),
                     torch.logit(t["metallic"].clamp(eps, 1 - eps)), 20 * (2 * t["cov"] - 1)], 1)
    ls = C.losses(raw, t)
    assert ls["normal"].item() < 0.02 and ls["albedo"].item() < 1e-3 and ls["depth"].item() < 1e-4
    assert ls["roughness"].item() < 1e-3 and ls["coverage"].item() < 1e-6
    worse = C.losses(raw + torch.randn_like(raw), t)
    for k in ("normal", "albedo", "depth", "roughness", "metallic", "coverage"):
        assert worse[k].item() > ls[k].item()


def test_object_weighted_normal_loss_moves_weight_to_object_pixels():
    """With object_normal_weight W the normals' loss weighs object pixels 1 + W against the rest, its weights'
    mean kept at 1: one error everywhere scores the same; an error on the object pixels alone scores more, one
    on the floor alone less, than without the weight."""
    H = W = 8
    normal = torch.zeros(1, 3, H, W)
    normal[:, 2] = 1.0
    obj = torch.zeros(1, 1, H, W)
    obj[..., :, : W // 4] = 1.0  # a quarter of the pixels are the object's
    t = {"albedo": torch.full((1, 3, H, W), 0.5), "normal": normal, "depth": torch.ones(1, 1, H, W),
         "roughness": torch.full((1, 1, H, W), 0.5), "metallic": torch.zeros(1, 1, H, W),
         "cov": torch.ones(1, 1, H, W), "object": obj}
    tilted = torch.tensor([0.0, np.sin(0.3), np.cos(0.3)], dtype=torch.float32).view(1, 3, 1, 1)

    def raw_with(mask):
        n = torch.where(mask.bool(), tilted.expand(1, 3, H, W), normal)
        return torch.cat([torch.zeros(1, 3, H, W), n, torch.zeros(1, 4, H, W)], 1)

    def l_n(mask, w):
        return C.losses(raw_with(mask), t, object_normal_weight=w)["normal"].item()

    everywhere, on_object, on_floor = torch.ones(1, 1, H, W), obj, 1.0 - obj
    assert abs(l_n(everywhere, 2.0) - l_n(everywhere, 0.0)) < 1e-5
    assert abs(l_n(everywhere, 0.0) - 0.3) < 1e-3
    assert l_n(on_object, 2.0) > l_n(on_object, 0.0) + 0.05
    assert l_n(on_floor, 2.0) < l_n(on_floor, 0.0) - 0.05
    # object pixels weigh 3×: the object's quarter carries 3 / (3 + 3) of the loss (the rest the angle of the
    # cosine's clamp at 0.9999, where the loss bottoms out)
    floor_angle = float(np.arccos(0.9999))
    assert abs(l_n(on_object, 2.0) - (0.3 * 0.5 + floor_angle * 0.5)) < 1e-4


def test_short_campaign_scores_promotes_and_resumes(clips, tmp_path):
    a = C.CampaignArgs(state=str(tmp_path / "state"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=3, eval_at=(2,), no_render=True, warmup=1, ckpt_every=100,
                       curve_md=str(tmp_path / "curve.md"), precision="fp32")
    st = C.Campaign(a, config=SMALL).run()
    assert st["step"] == 3 and st["core_seconds"] > 0
    rows = [json.loads(l) for l in (tmp_path / "state" / "curve.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2] and rows[0]["promoted"] and rows[0]["clips"] == 2
    for k in ("normal_object_deg", "albedo_si_psnr", "metallic_rmse_zero", "roughness_rmse_mean", "relight_psnr"):
        assert np.isfinite(rows[0]["video"][k])  # relighting: the one clip with a twin
    assert "| 2 |" in (md := (tmp_path / "curve.md").read_text()) and "![the learning curve](curve.png)" in md
    import cv2

    img = cv2.imread(str(tmp_path / "curve.png"))
    assert img is not None and img.shape[1] > img.shape[0] and (img < 128).any()  # a picture, with its lines
    assert (tmp_path / "state" / "best" / "ema.safetensors").is_file()
    # resumed: the step count, the optimiser and the curve continue
    a.max_steps, a.eval_at, a.precision = 5, (4,), "bf16"
    camp = C.Campaign(a, config=SMALL)
    assert camp.state["step"] == 3
    st = camp.run()
    assert st["step"] == 5 and st["steps_by_precision"] == {"fp32": 3, "bf16": 2}  # bfloat16 autocast resumed
    assert "to step 4 by the forward's precision" in (md := (tmp_path / "curve.md").read_text())
    assert "float32 3, bfloat16 1" in md  # the curve's row at step 4
    rows = [json.loads(l) for l in (tmp_path / "state" / "curve.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4]
    # the held-out report: the promoted weights beside the shipped bundle, same metrics
    rep = C.report_heldout(tmp_path / "state", clips / "tune", tmp_path / "heldout.md")
    assert rep["step"] == json.loads((tmp_path / "state" / "best" / "state.json").read_text())["step"]
    assert np.isfinite(rep["campaign"]["video"]["relight_psnr"])
    assert np.isfinite(rep["shipped"]["video"]["normal_object_deg"])
    assert (tmp_path / "heldout.md").read_text().count("\n| ") == 3  # header and two models
    # the figure to beat, shown under the learning curve
    shipped = C.write_shipped(tmp_path / "state", clips / "tune")
    assert json.loads(shipped.read_text())["video"]["normal_object_deg"] == rep["shipped"]["video"]["normal_object_deg"]
    C.write_curve_md(tmp_path / "state" / "curve.jsonl", tmp_path / "curve.md")
    assert "The shipped bundle's default decomposition" in (tmp_path / "curve.md").read_text()
    # the shipped checkpoint names the promoted step and the core-hours at its figures, not the campaign's now
    from diffren.train.checkpoint import read_checkpoint_meta

    C.export_checkpoint(tmp_path / "state", tmp_path / "ckpt")
    extra = read_checkpoint_meta(tmp_path / "ckpt", "pixel_inverse")["extra"]
    best = next(r for r in rows if r["step"] == extra["campaign_step"])
    assert extra["campaign_step"] == rep["step"] and extra["core_hours"] == best["core_hours"]
    # the committed resume point: EMA weights and state, enough to go on without the local state
    out = C.export_resume(tmp_path / "state", tmp_path / "resume")
    import shutil

    shutil.rmtree(tmp_path / "state")
    a.resume_from = str(out)
    resumed = C.Campaign(a)  # the network's shape from the resume point's state
    assert resumed.state["step"] == 5 and resumed.net.config == SMALL
    assert (tmp_path / "state" / "curve.jsonl").read_text() == (out / "curve.jsonl").read_text()
    from safetensors.torch import load_file

    assert all(v.dtype == torch.float16 for v in load_file(str(out / "ema.safetensors")).values()
               if v.is_floating_point())


def test_a_pool_past_its_memory_budget_reads_clips_when_drawn(clips):
    """Clips beyond ``memory_gb`` are kept as their cache paths and read when drawn: the batches are the
    same as from a pool that holds every clip."""
    held = C.ClipPool(clips / "cache")
    held.refresh(clips / "train", 10)
    size = sum(v.nbytes for v in held.clips[0].values() if isinstance(v, np.ndarray))
    lazy = C.ClipPool(clips / "cache", memory_gb=1.5 * size / 2 ** 30)  # room for one clip
    lazy.refresh(clips / "train", 10)
    assert len(lazy) == len(held) == 3 and isinstance(lazy.clips[0], dict)
    assert all(isinstance(c, Path) for c in lazy.clips[1:]) and lazy.held_bytes == size
    assert lazy.get(2)["name"] == held.clips[2]["name"]
    for seed in range(4):
        xa, ta = C.make_batch(held, np.random.default_rng(seed), 2, 2)
        xb, tb = C.make_batch(lazy, np.random.default_rng(seed), 2, 2)
        assert torch.equal(xa, xb) and all(torch.equal(ta[k], tb[k]) for k in ta)


def test_zoom_is_a_longer_lens_with_exact_rays():
    """A frame whose pixels hold their own camera-plane ray (linear in the pixel position) zoomed by s holds
    the rays of the narrower field of view tan(fov'/2) = s·tan(fov/2): the crop and the fov agree. Bound:
    OpenCV's bilinear warp places samples on a 1/32-pixel grid, so half of that times the ray's slope."""
    from diffren.runtime.geometry import camera_plane_rays

    F, H, W, fov = 2, 48, 64, 50.0
    rays = camera_plane_rays(H, W, fov).astype(np.float32)
    sub = {"rgb": np.broadcast_to(rays, (F, H, W, 3)).copy(), "object": np.zeros((F, H, W), bool),
           "fovs": np.full(F, fov, np.float32), "layout": np.array("x")}
    sub["object"][:, H // 2:, W // 2:] = True
    for s in (0.55, 0.8):
        z = C.zoom(sub, s)
        want = camera_plane_rays(H, W, float(z["fovs"][0]))
        slope = 2 * np.tan(np.radians(fov) / 2) / H  # the rays' change per source pixel
        assert np.abs(z["rgb"] - want).max() <= slope / 64 + 1e-6
        assert np.isclose(np.tan(np.radians(z["fovs"][0]) / 2), s * np.tan(np.radians(fov) / 2))
        assert z["object"].dtype == bool and z["object"][:, -1, -1].all() and not z["object"][:, 0, 0].any()
        assert z["layout"] == sub["layout"]


def test_batches_without_zoom_draw_what_they_drew_before(clips):
    pool = C.ClipPool(clips / "cache")
    pool.refresh(clips / "train", 10)
    xa, _ = C.make_batch(pool, np.random.default_rng(3), 2, 2)
    xb, _ = C.make_batch(pool, np.random.default_rng(3), 2, 2, zoom_p=0.0)
    xc, _ = C.make_batch(pool, np.random.default_rng(3), 2, 2, zoom_p=1.0)
    assert torch.equal(xa, xb) and not torch.equal(xa, xc)


def test_batches_carry_the_geometry_hint_in_about_half_the_windows(clips):
    """Clips with a hint get it in ≈ HINT_P of the windows (mirrored with the frames), zeros otherwise."""
    from diffren.runtime.pixel_inverse import IN

    pool = C.ClipPool(clips / "cache")
    pool.refresh(clips / "train", 10)
    for c in pool.clips:  # a known hint: a ramp along x
        F, H, W = c["rgb"].shape[:3]
        c["hint_depth"] = np.broadcast_to(np.linspace(-1, 1, W, dtype=np.float16), (F, H, W)).copy()
        c["hint_confidence"] = np.ones((F, H, W), np.float16)
    rng = np.random.default_rng(0)
    with_hint, mirrored = 0, 0
    n = 60
    for _ in range(n):
        x, _ = C.make_batch(pool, rng, 1, 2)
        h = x[:, IN["hint_depth"]].numpy()
        if x[:, IN["hint_confidence"]].numpy().max() > 0:
            with_hint += 1
            mirrored += bool(h[0, 0, 0, 0] > h[0, 0, 0, -1])  # the ramp runs the other way when mirrored
        else:
            assert not h.any()
    assert abs(with_hint / n - C.HINT_P) < 0.2 and 0 < mirrored < with_hint


def test_extra_data_gives_its_share_of_the_windows(clips):
    """--extra-data: a second pool gives about ``extra_share`` of the windows (none at 0, all at 1)."""
    pool = C.ClipPool(clips / "cache")
    pool.refresh(clips / "train", 10)
    extra = C.ClipPool(clips / "cache_extra")
    extra.refresh(clips / "tune", 10)
    for c in extra.clips:  # a mark to tell them apart: the extra clips' albedo is 0.25 wherever covered
        c["albedo"] = (0.25 * c["alpha"].astype(np.float32) * np.ones(3, np.float32)).astype(c["albedo"].dtype)
    rng = np.random.default_rng(0)

    def share(p, n=40):
        got = 0
        for _ in range(n):
            _, t = C.make_batch(pool, rng, 1, 2, extra, p)
            a = t["albedo"].numpy()
            got += bool(np.all((np.abs(a - 0.25) < 1e-3) | (a == 0)) and (a > 0).any())
        return got / n

    assert share(0.0) == 0.0 and share(1.0) == 1.0
    assert abs(share(0.5) - 0.5) < 0.2


def test_promotion_weighs_a_drop_against_its_standard_error():
    """promotes: the normals must improve; relighting or albedo may drop by less than the standard error of the
    mean clip-by-clip difference (here the differences ±0.3 dB about −0.01: SE 0.3·√(40/39)/√40 ≈ 0.05), not by
    more, and not at all without both steps' per-clip figures for the same clips."""
    rng = np.random.default_rng(0)
    names = [f"clip_{i:05d}" for i in range(40)]
    base = rng.normal(20.0, 2.0, 40)
    best = {"normal_object_deg": 28.6, "relight_psnr": float(base.mean()), "albedo_si_psnr": 19.9}
    best_clips = {"names": names, "relight_psnr": list(base), "albedo_si_psnr": [19.9] * 40}
    d = np.where(np.arange(40) % 2 == 0, 0.3, -0.3) - 0.01
    now_clips = {"names": names, "relight_psnr": list(base + d), "albedo_si_psnr": [20.1] * 40}
    now = {"normal_object_deg": 28.2, "relight_psnr": float((base + d).mean()), "albedo_si_psnr": 20.1}
    assert C.promotes(now, best, now_clips, best_clips)
    assert not C.promotes(now, best)  # no per-clip figures: any drop blocks it
    assert not C.promotes(now, best, now_clips, dict(best_clips, names=names[::-1]))  # other clips
    assert not C.promotes(dict(now, normal_object_deg=28.6), best, now_clips, best_clips)  # normals not better
    far = dict(now_clips, relight_psnr=list(base + d - 0.2))
    assert not C.promotes(dict(now, relight_psnr=float((base + d - 0.2).mean())), best, far, best_clips)
    assert C.promotes(now, None)


def test_metallic_weight_scales_the_classification_in_the_total_only():
    """``metallic_weight`` multiplies the metallic BCE in the total loss: the per-buffer losses stay the same,
    and the totals of two weights differ by the weights' difference times the BCE."""
    torch.manual_seed(0)
    H = W = 8
    raw = torch.randn(1, 10, H, W)
    t = {"albedo": torch.full((1, 3, H, W), 0.5), "normal": torch.nn.functional.normalize(torch.randn(1, 3, H, W), dim=1),
         "depth": torch.ones(1, 1, H, W), "roughness": torch.full((1, 1, H, W), 0.5),
         "metallic": (torch.rand(1, 1, H, W) > 0.5).float(), "cov": torch.ones(1, 1, H, W), "object": torch.ones(1, 1, H, W)}
    a, b = C.losses(raw, t, metallic_weight=C.METALLIC_WEIGHT), C.losses(raw, t, metallic_weight=2.0)
    for k in ("normal", "albedo", "depth", "roughness", "metallic", "coverage"):
        assert torch.equal(a[k], b[k])
    assert abs((b["total"] - a["total"]).item() - (2.0 - C.METALLIC_WEIGHT) * a["metallic"].item()) < 1e-5


def test_renderer_id_names_the_forward_graphs_only():
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    graphs = C.forward_graphs(Renderer(load_bundle()))  # the shipped bundle's default forward path
    assert "guided_decoder" in graphs and "forward_unet" in graphs
    m = {"graphs": {k: {"sha256": f"{i:064x}"} for i, k in enumerate(graphs + ("pixel_inverse",))}}
    rid = C.renderer_id(m, graphs)
    m["graphs"]["pixel_inverse"]["sha256"] = "f" * 64  # another inverse network: the same renderer
    assert C.renderer_id(m, graphs) == rid
    m["graphs"]["guided_decoder"]["sha256"] = "e" * 64  # another forward decoder: another renderer
    assert C.renderer_id(m, graphs) != rid


def test_a_best_scored_by_another_renderer_is_scored_again(clips, tmp_path):
    """The promotion compares relighting figures of one forward renderer: a best whose figures came from
    another one (the bundle's forward graphs changed) is scored again at the next start, and its figures
    and renderer replaced; the step stays the best."""
    a = C.CampaignArgs(state=str(tmp_path / "state"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=2, eval_at=(2,), no_render=True, warmup=1, ckpt_every=100, precision="fp32")
    C.Campaign(a, config=SMALL).run()
    saved = tmp_path / "state" / "last" / "state.json"
    st = json.loads(saved.read_text())
    rid, true_relight = st["best"]["renderer"], st["best"]["relight_psnr"]
    assert rid and np.isfinite(true_relight)
    st["best"].update(renderer="another", relight_psnr=-1.0)
    saved.write_text(json.dumps(st))
    st = C.Campaign(a, config=SMALL).run()  # no steps left: only the start's checks
    assert st["best"]["renderer"] == rid and st["best"]["step"] == 2
    assert abs(st["best"]["relight_psnr"] - true_relight) < 1e-6


def test_the_resume_point_keeps_the_promoted_weights_or_scores_the_resumed_ones(clips, tmp_path):
    """A resume on a machine without the local state ships what was promoted: the resume point carries the
    promoted weights where they are not the EMA's; one without them scores the resumed weights, which then
    are the figure to beat (the promoted step's figures kept beside them)."""
    import shutil

    from safetensors.torch import load_file

    a = C.CampaignArgs(state=str(tmp_path / "state"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=3, eval_at=(2,), no_render=True, warmup=1, ckpt_every=100, precision="fp32",
                       relight=False)
    C.Campaign(a, config=SMALL).run()  # promoted at step 2, stopped at 3
    best = load_file(str(tmp_path / "state" / "best" / "ema.safetensors"))
    out = C.export_resume(tmp_path / "state", tmp_path / "resume")
    assert (out / "best.safetensors").is_file()
    shutil.rmtree(tmp_path / "state")
    a.resume_from = str(out)
    st = C.Campaign(a).run()  # no steps left: only the start's checks
    assert st["best"]["step"] == 2
    kept = load_file(str(tmp_path / "state" / "best" / "ema.safetensors"))
    assert all(torch.allclose(kept[k], best[k].half().float()) for k in best if best[k].is_floating_point())
    # an older resume point, without the promoted weights
    (out / "best.safetensors").unlink()
    shutil.rmtree(tmp_path / "state")
    st = C.Campaign(a).run()
    assert st["best"]["step"] == 3 and st["best"]["replaced"]["step"] == 2
    assert np.isfinite(st["best"]["normal_object_deg"]) and st["best"]["per_clip"]["names"]
    assert (tmp_path / "state" / "best" / "ema.safetensors").is_file()


def test_a_decay_branch_lets_the_rate_fall_to_zero_and_scores_its_end(clips, tmp_path):
    """--decay-steps N on a copy of the state: the learning rate falls linearly from where the branch starts
    to 0 over N steps, the run stops there with its EMA scored (a curve row naming the decay), and a resumed
    branch goes on with the decay it started."""
    import shutil

    a = C.CampaignArgs(state=str(tmp_path / "main"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=2, eval_at=(100,), no_render=True, warmup=1, ckpt_every=100,
                       precision="fp32", relight=False)
    C.Campaign(a, config=SMALL).run()
    shutil.copytree(tmp_path / "main", tmp_path / "branch")
    a.state, a.decay_steps, a.max_steps, a.zoom_p = str(tmp_path / "branch"), 4, 10 ** 9, 0.5
    a.hours = 0.0  # stopped at once: the branch's start is recorded, no step taken
    st = C.Campaign(a, config=SMALL).run()
    assert st["decay"] == {"from": 2, "steps": 4} and st["step"] == 2
    a.hours = 1.0
    camp = C.Campaign(a, config=SMALL)
    st = camp.run()
    assert st["step"] == 6 and st["decay"]["from"] == 2  # resumed: the decay it started, not a new one
    assert [camp._decay_factor(s) for s in (2, 3, 5, 6)] == [1.0, 0.75, 0.25, 0.0]
    assert camp.opt.param_groups[0]["lr"] == pytest.approx(a.lr * 0.25)  # the last step's rate
    rows = [json.loads(l) for l in (tmp_path / "branch" / "curve.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 6 and rows[-1]["decay"] == {"from": 2, "steps": 4} and rows[-1]["zoom_p"] == 0.5
    C.write_curve_md(tmp_path / "branch" / "curve.jsonl", tmp_path / "curve.md")
    assert "(`--zoom-p 0.5`, from step 2)" in (tmp_path / "curve.md").read_text()  # where the branch began


def test_rollback_to_best_makes_the_promoted_weights_the_main_line(clips, tmp_path):
    """--rollback-to-best: the state's network and EMA become the promoted weights, the optimiser state goes,
    the step count goes on and the state says when, to which step and why."""
    from safetensors.torch import load_file

    a = C.CampaignArgs(state=str(tmp_path / "state"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=3, eval_at=(1,), no_render=True, warmup=1, ckpt_every=100,
                       precision="fp32", relight=False)
    C.Campaign(a, config=SMALL).run()  # promoted at step 1, stopped at 3
    best = load_file(str(tmp_path / "state" / "best" / "ema.safetensors"))
    st = C.rollback_to_best(tmp_path / "state", "a test")
    assert st["rollbacks"][-1]["at"] == 3 and st["rollbacks"][-1]["to"] == 1 and st["rollbacks"][-1]["why"] == "a test"
    assert not (tmp_path / "state" / "last" / "optim.pt").exists()
    C.write_curve_md(tmp_path / "state" / "curve.jsonl", tmp_path / "curve.md")
    assert "At step 3" in (md := (tmp_path / "curve.md").read_text()) and "of step 1 (`--rollback-to-best`): a test" in md
    camp = C.Campaign(a, config=SMALL)
    assert camp.state["step"] == 3
    for k, v in camp.net.state_dict().items():
        assert torch.equal(v, best[k]) and torch.equal(camp.ema.model.state_dict()[k], best[k])
    with pytest.raises(C.DiffrenError, match="no promoted weights"):
        (tmp_path / "state" / "best" / "ema.safetensors").unlink()
        C.rollback_to_best(tmp_path / "state", "again")


def test_min_clips_renders_before_the_first_step(clips, tmp_path):
    """--min-clips N: a data directory with fewer clips is rendered up to N (the synth CLI, the campaign's
    seed) before any step is taken."""
    data = tmp_path / "train"  # empty: the first render gives render_clips, --min-clips the rest

    a = C.CampaignArgs(state=str(tmp_path / "state"), data=str(data), tune=str(clips / "tune"), clips=2, window=2,
                       max_steps=1, eval_at=(100,), warmup=1, ckpt_every=100, precision="fp32", relight=False,
                       min_clips=3, render_clips=1, render_every=10 ** 6, spp=1, aov_spp=1)
    st = C.Campaign(a, config=SMALL).run()
    assert st["train_clips"] == 3 and (data / "clip_00002" / "clip.json").is_file() and st["step"] == 1
    assert st["render_seconds"] > 0


def test_network_compare_scores_states_clip_by_clip_for_paired_compare(clips, tmp_path):
    """experiments/network_compare.py: a state's EMA weights (last, and best with @best) scored on a split with
    every SHIP_KEYS figure per clip; a network against itself differs by exactly 0 on every clip."""
    import importlib.util

    root = Path(__file__).resolve().parents[1] / "experiments"
    mods = {}
    for name in ("network_compare", "paired_compare"):
        spec = importlib.util.spec_from_file_location(name, root / f"{name}.py")
        mods[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mods[name])

    a = C.CampaignArgs(state=str(tmp_path / "s"), data=str(clips / "train"), tune=str(clips / "tune"), clips=2,
                       window=2, max_steps=2, eval_at=(1,), no_render=True, warmup=1, ckpt_every=100,
                       precision="fp32", relight=False)
    C.Campaign(a, config=SMALL).run()
    out = tmp_path / "nets"
    assert mods["network_compare"].main(["--split", str(clips / "tune"), "--net", f"last={tmp_path / 's'}",
                                         "--net", f"again={tmp_path / 's'}", "--net", f"best={tmp_path / 's'}@best",
                                         "--out", str(out), "--cache", str(tmp_path / "cache")]) == 0
    last, again, best = (json.loads((out / f"{n}.json").read_text())["tune"] for n in ("last", "again", "best"))
    assert (last["step"], best["step"]) == (2, 1) and last["per_clip"]["names"] == ["clip_00000", "clip_00001"]
    assert set(C.SHIP_KEYS) <= set(last["per_clip"])
    for k in C.SHIP_KEYS:
        m, se, n = mods["paired_compare"].paired(last, again, k)
        assert n >= 1 and m == 0.0
    assert np.isfinite(last["video"]["relight_psnr"])  # the split's one relit twin
