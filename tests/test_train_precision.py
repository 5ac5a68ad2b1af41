"""train/precision.py: the bfloat16 autocast choice for CPU training."""
import copy

import pytest
import torch

from diffren.train.pixel_inverse import PixelInverseConfig, PixelInverseNet
from diffren.train.precision import MIN_SPEEDUP, autocast, choose_precision

SMALL = PixelInverseConfig(widths=(8, 16, 16, 32, 32), enc_blocks=(1, 1, 1, 1, 1), dec_blocks=(1, 1, 1, 1, 1),
                           head_channels=8)


def _net_and_input():
    torch.manual_seed(0)
    net = PixelInverseNet(SMALL)
    with torch.no_grad():  # a head that is not near zero, so that relative errors mean something
        net.head.weight.normal_(0, 0.1)
    return net, torch.randn(4, SMALL.in_channels, 32, 32)


def test_asked_for_precisions_are_kept_and_others_refused():
    net, x = _net_and_input()
    for p in ("fp32", "bf16"):
        assert choose_precision(p, net, lambda n: n(x, 2))[0] == p
    with pytest.raises(ValueError):
        choose_precision("fp16", net, lambda n: n(x, 2))
    with pytest.raises(ValueError):
        autocast("auto")


def test_auto_follows_its_rule_and_leaves_the_network_alone():
    net, x = _net_and_input()
    before = copy.deepcopy(net.state_dict())
    chosen, how = choose_precision("auto", net, lambda n: n(x, 2))
    assert chosen in ("fp32", "bf16")
    if "speedup" in how:  # timed both ways: bf16 exactly when it is MIN_SPEEDUP times as fast
        assert (chosen == "bf16") == (how["fp32_s"] >= MIN_SPEEDUP * how["bf16_s"])
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert all(p.grad is None for p in net.parameters())


def test_bf16_forward_agrees_with_fp32_within_its_rounding():
    """bfloat16 keeps 8 significant bits (unit roundoff u = 2^-8 with rounding to nearest, 2^-9 of a
    value's magnitude at most); the error of a chain of L rounded layers is at most about L·u of the
    output's scale. The network's longest path (stem, 5 levels down and 4 up, each a ResBlock of two
    convolutions, plus upsampling convolutions and the head) has under 32 rounded layers."""
    net, x = _net_and_input()
    net.eval()
    with torch.no_grad():
        ref = net(x, 2)
        with autocast("bf16"):
            low = net(x, 2)
    assert low.dtype == torch.bfloat16
    rel = ((low.float() - ref).square().mean().sqrt() / ref.square().mean().sqrt()).item()
    assert 0 < rel <= 32 * 2.0 ** -8
