"""train/lora.py + train/train_lora.py: the forward model's real-domain LoRA, its training and its merge at export."""
import copy
import hashlib
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from diffren.export.bundle import TINY_ENV, TINY_UNET, export_bundle, make_tiny_checkpoints, randomize_  # noqa: E402
from diffren.train.checkpoint import load_checkpoint  # noqa: E402
from diffren.train.cli import main as train_main  # noqa: E402
from diffren.train.lora import (LoRAAdapters, LoRAConfig, attach, load_forward_lora, merge_lora, save_forward_lora, target_layers)
from diffren.train.train_lora import LoRATrainArgs, train_forward_lora  # noqa: E402
from diffren.train.unet import SpatioTemporalUNet, UNetConfig  # noqa: E402

from conftest import make_clip  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def net_and_inputs():
    g = torch.Generator().manual_seed(0)
    cfg = UNetConfig.forward(env_channels=TINY_ENV.channels, **TINY_UNET)
    net = randomize_(SpatioTemporalUNet(cfg), g).eval()
    B, F, h, w = 2, 2, 8, 6
    x = torch.randn((B, F, 4, h, w), generator=g)
    cond = torch.randn((B, F, 25, h, w), generator=g)
    env = [torch.randn((B, F, c, -(-h // 2**k), -(-w // 2**k)), generator=g) for k, c in enumerate(TINY_ENV.channels)]
    args = (x, torch.tensor([-0.3, 0.4]), cond, None, env)
    return net, args


def _random_lora(net, cfg=LoRAConfig(rank=3, alpha=6.0), seed=1):
    ad = LoRAAdapters(net, cfg)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ad.parameters():
            p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return ad


@torch.no_grad()
def test_targets_cover_attention_and_resblock_convs(net_and_inputs):
    net, _ = net_and_inputs
    paths = list(target_layers(net))
    assert any(p.endswith("spatial.attn.to_q") for p in paths) and any(p.endswith("cross.attn.to_kv") for p in paths)
    assert any(p.endswith("temporal.attn.proj") for p in paths) and any(p.endswith("res.conv2") for p in paths)
    assert len(target_layers(net, ("attn", "res", "emb", "skip", "io"))) > len(paths)


@torch.no_grad()
def test_zero_init_equals_base_and_off_is_exactly_base(net_and_inputs):
    net, args = net_and_inputs
    net = copy.deepcopy(net)
    y_base = net(*args)
    ad = LoRAAdapters(net, LoRAConfig(rank=4))
    assert all(torch.count_nonzero(ad.layer(p).B) == 0 for p in ad.paths)  # B = 0 at init
    hooks = attach(net, ad)
    with hooks.enabled(True):
        assert torch.equal(net(*args), y_base)  # zero-initialised B: the adapted model is the base
    ad.load_lora_state(_random_lora(net, ad.config).lora_state())
    assert torch.equal(net(*args), y_base)  # off (the default): bit-exact base
    with hooks.enabled(True):
        y_on = net(*args)
    assert (y_on - y_base).abs().max() > 1e-2
    with hooks.enabled(False):
        assert torch.equal(net(*args), y_base)
    hooks.detach()
    assert torch.equal(net(*args), y_base)


@torch.no_grad()
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_merged_equals_unmerged_lora_on(net_and_inputs, scale, tmp_path):
    net, args = net_and_inputs
    on = copy.deepcopy(net)
    ad = _random_lora(on)
    hooks = attach(on, ad, scale=scale)
    with hooks.enabled(True):
        y_on = on(*args)
    merged = merge_lora(copy.deepcopy(net), ad, scale)
    y_m = merged(*args)
    assert (y_on - net(*args)).abs().max() > 1e-2
    assert (y_m - y_on).abs().max().item() < 1e-5 * max(1.0, y_on.abs().max().item())
    # through the checkpoint: save → load → merge gives the same network
    save_forward_lora(tmp_path, ad, {"step": 0})
    lo = load_forward_lora(tmp_path)
    assert lo["config"] == ad.config and lo["base"] is None
    y_ck = merge_lora(copy.deepcopy(net), lo, scale)(*args)
    assert (y_ck - y_m).abs().max().item() < 1e-6


# --------------------------------------------------------------------------- training + export


@pytest.fixture(scope="module")
def family(tmp_path_factory):
    """Tiny checkpoints + a synthetic and a 'real' clip dir (2 frames of 32×32)."""
    base = tmp_path_factory.mktemp("lora")
    ckpt = make_tiny_checkpoints(base / "ckpt", seed=0)
    for i in range(2):
        make_clip(base / "synth" / f"s{i}", seed=i, height=32, width=32)
        make_clip(base / "realclips" / f"r{i}", seed=10 + i, height=32, width=32)
    return base, ckpt


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_lora_training_runs_resumes_and_exports(family):
    base, ckpt = family
    fwd_sha = _sha(ckpt / "forward.safetensors")
    out = base / "lora_out"
    a = LoRATrainArgs(data=str(base / "synth"), real=str(base / "realclips"), out=str(out), init=str(ckpt), steps=2,
                      batch=1, frames=2, ckpt_every=1, log_every=1, rank=2, warmup=1, progress=False)
    s = train_forward_lora(a)
    assert s["step"] == 2 and np.isfinite(s["loss_synth"]) and np.isfinite(s["loss_real"]) and s["base"] == "trained"
    lo = load_forward_lora(out)
    assert lo["extra"]["step"] == 2 and lo["base"] is not None and lo["env"] is not None
    assert any(torch.count_nonzero(t) > 0 for k, t in lo["tensors"].items() if k.endswith("lora_B"))  # it learned
    assert _sha(ckpt / "forward.safetensors") == fwd_sha  # the synthetic-only forward is untouched
    # resume to step 3 through the CLI
    rc = train_main(["forward-lora", "--data", str(base / "synth"), "--real", str(base / "realclips"), "--out", str(out),
                     "--init", str(ckpt), "--steps", "3", "--batch", "1", "--frames", "2", "--rank", "2",
                     "--warmup", "1", "--log-every", "1", "--no-progress"])
    assert rc == 0
    lo3 = load_forward_lora(out)
    assert lo3["extra"]["step"] == 3
    a.out, a.steps = str(base / "lora_straight"), 3  # the same run without the interruption: bit-identical
    train_forward_lora(a)
    straight = load_forward_lora(base / "lora_straight")
    assert all(torch.equal(straight["tensors"][k], t) for k, t in lo3["tensors"].items())
    assert all(torch.equal(straight["base"][k], t) for k, t in lo3["base"].items())
    rows = (out / "forward_lora.log.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2, 3]
    # resuming with another rank is refused: a user error (exit 1, one line), not a traceback
    assert train_main(["forward-lora", "--data", str(base / "synth"), "--real", str(base / "realclips"), "--out", str(out),
                       "--init", str(ckpt), "--steps", "4", "--rank", "3", "--frames", "2", "--no-progress"]) == 1
    assert load_forward_lora(out)["extra"]["step"] == 3

    # export: forward_lora lives beside the family's checkpoints; merged at the chosen scale
    fam = base / "fam"
    fam.mkdir()
    for f in ckpt.iterdir():
        (fam / f.name).write_bytes(f.read_bytes())
    for f in ("forward_lora.safetensors", "forward_lora.json"):
        (fam / f).write_bytes((out / f).read_bytes())
    m = export_bundle(fam, base / "bundle", verify=True, log=lambda *a: None, lora_scale=0.5)  # parity on the merged net
    info = m["training"]["forward"]["lora"]
    assert info["lora_scale"] == 0.5 and info["config"]["rank"] == 2 and info["step"] == 3 and info["base_trained"]
    assert json.loads((base / "bundle" / "manifest.json").read_text())["training"]["forward"]["lora"]["lora_scale"] == 0.5
    # the exported forward graph is the merged network: base (co-trained) + 0.5·LoRA
    import onnxruntime as ort

    net, _, _ = load_checkpoint(fam, "forward")
    net.load_state_dict(lo3["base"])
    merge_lora(net, lo3, 0.5)
    g = torch.Generator().manual_seed(3)
    feeds = {"x": torch.randn((1, 2, 4, 4, 4), generator=g), "c_noise": torch.tensor([0.1]),
             "cond": torch.randn((1, 2, 25, 4, 4), generator=g)}
    env = [torch.randn((1, 2, c, -(-4 // 2**k), -(-4 // 2**k)), generator=g) for k, c in enumerate(TINY_ENV.channels)]
    with torch.no_grad():
        ref = net(feeds["x"], feeds["c_noise"], feeds["cond"], None, env).numpy()
    sess = ort.InferenceSession(str(base / "bundle" / "forward_unet.onnx"), providers=["CPUExecutionProvider"])
    run = {k: v.numpy() for k, v in feeds.items()} | {f"env_feat_{k}": e.numpy() for k, e in enumerate(env)}
    got = sess.run(["F_x"], run)[0]
    assert np.abs(got - ref).max() < 1e-4 * max(1.0, np.abs(ref).max())


def test_frozen_base_trains_lora_only(family):
    base, ckpt = family
    out = base / "lora_frozen"
    a = LoRATrainArgs(data=str(base / "synth"), real=str(base / "realclips"), out=str(out), init=str(ckpt), steps=1,
                      batch=1, frames=2, log_every=1, rank=2, warmup=1, freeze_base=True, progress=False)
    s = train_forward_lora(a)
    assert s["base"] == "frozen" and np.isfinite(s["loss_synth"])  # the synthetic term is still monitored
    lo = load_forward_lora(out)
    assert lo["base"] is None and lo["env"] is None
