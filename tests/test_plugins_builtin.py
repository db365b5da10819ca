"""Unit tests of the built-in plugins (drivefx_plugins): what is specific to each module.

The generic contract (shapes, gradients, PPO learn, save/load for every
extractor) lives in the contract kit; these tests check the paper's block math,
the ablations, the classic stacks against their references, and that weight files
saved from torchvision's and timm's full models load into our backbones.
"""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

from drivefx_core import DrivefxError, build_extractor, get_registry
from drivefx_core.errors import UnknownExtractorError
from drivefx_plugins import classic, sam_autograd, sam_msnet, timm_models, torchvision_models
from drivefx_plugins.sam_msnet import SamBlock, SpatialAttention

SAM_NAMES = ("sam_msnet", "sam_msnet_nosam", "sam_msnet_3x3", "sam_msnet_7x7")


def space(c: int = 1, h: int = 150, w: int = 150) -> gym.spaces.Box:
    return gym.spaces.Box(0, 255, (c, h, w), np.uint8)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# -- sam_msnet ----------------------------------------------------------------


def test_spatial_attention_is_cbam_sam():
    sam = SpatialAttention()
    assert isinstance(sam.conv, nn.Conv2d)
    assert sam.conv.in_channels == 2 and sam.conv.out_channels == 1
    assert sam.conv.kernel_size == (7, 7) and sam.conv.padding == (3, 3)
    f = torch.randn(3, 5, 20, 17) * 4
    a = sam(f)
    assert a.shape == (3, 1, 20, 17)
    assert a.min() >= 0 and a.max() <= 1
    # sigmoid(conv7x7([mean_c; max_c])), average map first, in plain NCHW
    pooled = torch.cat([f.mean(1, keepdim=True), f.amax(1, keepdim=True)], 1)
    ref = torch.sigmoid(F.conv2d(pooled, sam.conv.weight, sam.conv.bias, padding=3))
    torch.testing.assert_close(a, ref)


def test_sam_block_math_residual_then_relu_then_pool():
    block = SamBlock(2, 4, kernel_size=3, use_sam=True)
    seen = {}
    block.conv.register_forward_hook(lambda m, i, o: seen.__setitem__("f", o))
    block.sam.register_forward_hook(lambda m, i, o: seen.__setitem__("a", o))
    x = torch.randn(2, 2, 12, 10)
    out = block(x)
    f, a = seen["f"], seen["a"]
    assert f.shape == (2, 4, 12, 10)  # padding "same"
    torch.testing.assert_close(out, F.max_pool2d(torch.relu(f + f * a), 2))
    assert out.shape == (2, 4, 6, 5)

    plain = SamBlock(2, 4, kernel_size=7, use_sam=False)
    assert plain.sam is None and plain.conv.kernel_size == (7, 7)
    torch.testing.assert_close(plain(x), F.max_pool2d(torch.relu(plain.conv(x)), 2))


def _reference_block(block, x):
    """The paper's formula in plain autograd ops: maxpool(relu(f + f * a))."""
    f = F.conv2d(x, block.conv.weight, block.conv.bias, padding="same")
    pooled = torch.cat([f.mean(1, keepdim=True), f.max(1, keepdim=True).values], 1)
    a = torch.sigmoid(F.conv2d(pooled, block.sam.conv.weight, block.sam.conv.bias, padding=3))
    return F.max_pool2d(torch.relu(f + f * a), 2)


@pytest.mark.parametrize("channels_last", [False, True])
def test_sam_block_optimised_equals_reference_formula_and_gradients(channels_last):
    torch.manual_seed(0)
    block = SamBlock(3, 6, kernel_size=3, use_sam=True).double()
    x = torch.randn(2, 3, 14, 12, dtype=torch.float64)
    if channels_last:
        block = block.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    g = torch.randn(2, 6, 7, 6, dtype=torch.float64)
    params = [x, *block.parameters()]
    out = block(x)
    grads = torch.autograd.grad(out, params, g)
    ref = _reference_block(block, x)
    ref_grads = torch.autograd.grad(ref, params, g)
    torch.testing.assert_close(out, ref)
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want)
    # and in float32 (the default), same tolerance as any float reordering
    block32, x32 = block.float(), x.detach().float().requires_grad_(True)
    out32 = block32(x32)
    torch.testing.assert_close(out32, _reference_block(block32, x32))
    (gx,) = torch.autograd.grad(out32, x32, g.float())
    (rgx,) = torch.autograd.grad(_reference_block(block32, x32), x32, g.float())
    torch.testing.assert_close(gx, rgx)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [False, True])
def test_sam_channel_pool_matches_autograd_exactly_with_ties(dtype, channels_last):
    """Integer-valued maps are full of ties: the max's gradient must go where max(dim) points."""
    torch.manual_seed(0)
    for shape in [(2, 8, 11, 9), (3, 4, 10, 12), (2, 16, 7, 7)]:
        x = torch.randint(-2, 3, shape).to(dtype)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        g = torch.randint(-3, 4, (shape[0], 2, *shape[2:])).to(dtype)
        x1, x2 = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
        got = sam_autograd._ChannelMeanMax.apply(x1)
        want = torch.cat([x2.mean(1, keepdim=True), x2.max(1, keepdim=True).values], 1)
        assert torch.equal(got, want)
        (gx1,) = torch.autograd.grad(got, x1, g)
        (gx2,) = torch.autograd.grad(want, x2, g)
        assert torch.equal(gx1, gx2)


@pytest.mark.parametrize("channels", [8, 16, 32, 6])
def test_sam_bf16_channel_mean_is_bit_identical_to_mean(channels):
    torch.manual_seed(1)
    for scale in (1e-3, 1.0, 1e3):
        x = (torch.randn(4, channels, 19, 17) * scale).bfloat16()
        assert torch.equal(sam_autograd._channel_mean(x), x.mean(1, keepdim=True))


@pytest.mark.parametrize("channels_last", [False, True])
def test_sam_same_conv_gradients_match_conv2d(channels_last):
    torch.manual_seed(2)
    x = torch.randn(2, 2, 9, 8, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    w = torch.randn(1, 2, 7, 7, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, dtype=torch.float64, requires_grad=True)
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(sam_autograd._SameConv.apply, (x, w, b))
    g = torch.randn(2, 1, 9, 8, dtype=torch.float64)
    got = torch.autograd.grad(sam_autograd._SameConv.apply(x, w, b), (x, w, b), g)
    want = torch.autograd.grad(F.conv2d(x, w, b, padding=3), (x, w, b), g)
    for a, e in zip(got, want, strict=True):
        torch.testing.assert_close(a, e)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    assert got[0].is_contiguous(memory_format=layout)  # the input gradient keeps the input's layout


def _reference_attend_and_pool(f, w, b):
    pooled = torch.cat([f.mean(1, keepdim=True), f.max(1, keepdim=True).values], 1)
    a = torch.sigmoid(F.conv2d(pooled, w, b, padding=w.shape[-1] // 2))
    return F.max_pool2d(f + f * a, 2)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("shape", [(2, 8, 11, 9), (3, 4, 10, 12), (2, 16, 7, 7)])
def test_sam_fused_attention_and_pool_match_the_formula_with_ties(channels_last, shape):
    """Integer-valued maps tie in the channel max and in the 2x2 pool: routing must match."""
    torch.manual_seed(3)
    f = torch.randint(-2, 3, shape).double()
    if channels_last:
        f = f.contiguous(memory_format=torch.channels_last)
    w = torch.randn(1, 2, 7, 7, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, dtype=torch.float64, requires_grad=True)
    f1, f2 = f.clone().requires_grad_(True), f.clone().requires_grad_(True)
    got = sam_autograd._AttendAndPool.apply(f1, w, b)
    want = _reference_attend_and_pool(f2, w, b)
    torch.testing.assert_close(got, want)
    g = torch.randn_like(want)
    for a, e in zip(torch.autograd.grad(got, (f1, w, b), g),
                    torch.autograd.grad(want, (f2, w, b), g), strict=True):
        torch.testing.assert_close(a, e)
    assert torch.autograd.gradcheck(sam_autograd._AttendAndPool.apply,
                                    (torch.randn(2, 3, 5, 6, dtype=torch.float64, requires_grad=True), w, b))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
def test_sam_half_precision_gather_and_unique_scatter_are_exact(dtype):
    torch.manual_seed(5)
    x = torch.randn(3, 4, 10, 12).to(dtype)
    _, idx = F.max_pool2d(x.float(), 2, return_indices=True)  # unique per plane
    idx3 = idx.view(3, 4, -1)
    x3 = x.view(3, 4, -1)
    assert torch.equal(sam_autograd._gather(x3, 2, idx3), x3.gather(2, idx3))
    src = torch.randn(idx3.shape).to(dtype)
    got, want = x3.clone(), x3.clone()
    sam_autograd._add_at_unique(got, 2, idx3, src)
    want.scatter_add_(2, idx3, src)
    assert torch.equal(got, want)


@pytest.mark.parametrize("channels_last", [False, True])
def test_sam_fused_block_in_bf16_agrees_with_the_module_path(channels_last):
    """The hooked (module-by-module) and fused paths compute the same bf16 block."""
    torch.manual_seed(6)
    block = SamBlock(1, 8, 7, use_sam=True)
    x = torch.rand(4, 1, 30, 30)
    if channels_last:
        block = block.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)

    def run():
        xx = x.clone().requires_grad_(True)
        with torch.autocast("cpu", torch.bfloat16):
            out = block(xx)
        (gx,) = torch.autograd.grad(out.float().sum(), xx)
        return out.float(), gx

    fused = run()
    handle = block.sam.register_forward_hook(lambda *args: None)  # forces the module path
    modules = run()
    handle.remove()
    torch.testing.assert_close(fused[0], modules[0], rtol=0, atol=0)  # same forward ops
    torch.testing.assert_close(fused[1], modules[1], rtol=2e-2, atol=2e-2)  # bf16 rounding order


def test_sam_hooks_on_the_attention_get_the_map_and_the_same_output():
    torch.manual_seed(4)
    block = SamBlock(1, 4, 3, use_sam=True)
    x = torch.rand(2, 1, 12, 12)
    fused = block(x)
    maps = []
    handle = block.sam.register_forward_hook(lambda mod, inp, out: maps.append(out))
    hooked = block(x)
    handle.remove()
    assert len(maps) == 1 and maps[0].shape == (2, 1, 12, 12)
    torch.testing.assert_close(hooked, fused)


def test_sam_channel_pool_gradcheck():
    x = torch.randn(2, 4, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sam_autograd._ChannelMeanMax.apply, (x,))
    xc = torch.randn(2, 4, 5, 3, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
    assert torch.autograd.gradcheck(sam_autograd._ChannelMeanMax.apply, (xc.requires_grad_(True),))


def test_sam_msnet_variants_registered_with_expected_options():
    reg = get_registry()
    for name in SAM_NAMES:
        spec = reg.get(name)
        assert spec.family == "paper" and spec.owns_projection and spec.pretrained is None
    assert reg.get("sam_msnet").options == sam_msnet.DEFAULTS
    assert reg.get("sam_msnet_nosam").options["use_sam"] is False
    assert tuple(reg.get("sam_msnet_3x3").options["branches"]) == (3,)
    assert tuple(reg.get("sam_msnet_7x7").options["branches"]) == (7,)


def test_sam_msnet_ablations_differ_as_expected():
    ext = {n: build_extractor(n) for n in SAM_NAMES}
    nets = {n: e.backbone for n, e in ext.items()}
    sams = {n: [m for m in net.modules() if isinstance(m, SpatialAttention)] for n, net in nets.items()}
    blocks = len(sam_msnet.DEFAULTS["widths"])
    assert len(sams["sam_msnet"]) == 2 * blocks
    assert len(sams["sam_msnet_3x3"]) == len(sams["sam_msnet_7x7"]) == blocks
    assert sams["sam_msnet_nosam"] == []
    per_sam = 2 * 7 * 7 + 1
    assert n_params(nets["sam_msnet"]) - n_params(nets["sam_msnet_nosam"]) == 2 * blocks * per_sam

    assert list(nets["sam_msnet"].branches) == ["k3", "k7"]
    assert list(nets["sam_msnet_3x3"].branches) == ["k3"]
    assert list(nets["sam_msnet_7x7"].branches) == ["k7"]
    for name, k in (("sam_msnet_3x3", 3), ("sam_msnet_7x7", 7)):
        convs = [m for m in nets[name].modules() if isinstance(m, nn.Conv2d) and m.in_channels != 2]
        assert {c.kernel_size for c in convs} == {(k, k)}
    # one branch: the first fully connected layer sees half the features
    fc_in = {n: net.head[0].in_features for n, net in nets.items()}
    assert fc_in["sam_msnet_3x3"] == fc_in["sam_msnet_7x7"] == fc_in["sam_msnet"] // 2
    # the branches alone add up to the full net's convs
    conv_p = {n: n_params(net.branches) for n, net in nets.items()}
    assert conv_p["sam_msnet_3x3"] + conv_p["sam_msnet_7x7"] == conv_p["sam_msnet"]

    obs = torch.rand(2, 1, 150, 150)
    for e in ext.values():
        y = e(obs)
        assert y.shape == (2, 256) and (y >= 0).all()
        assert isinstance(e.projection, nn.Identity)  # the net ends in its own ReLU


def test_sam_msnet_attention_maps_captured_with_hooks():
    ext = build_extractor("sam_msnet", space(4, 96, 128), features_dim=64)
    maps = []
    for m in ext.backbone.modules():
        if isinstance(m, SpatialAttention):
            m.register_forward_hook(lambda mod, inp, out: maps.append(out.shape))
    ext(torch.rand(2, 4, 96, 128))
    assert maps == [(2, 1, 96, 128), (2, 1, 48, 64), (2, 1, 24, 32)] * 2


def test_sam_msnet_options():
    ext = build_extractor(
        "sam_msnet", widths=[4, 8], hidden=[], grid=None, branches=[3, 5], features_dim=32
    )
    net = ext.backbone
    assert list(net.branches) == ["k3", "k5"]
    assert len(net.head) == 2  # Linear(., 32) + ReLU only
    assert net.head[0].in_features == 2 * 8 * 37 * 37  # full map flattened: 150 -> 75 -> 37
    assert ext(torch.rand(1, 1, 150, 150)).shape == (1, 32)
    grid4 = build_extractor("sam_msnet", grid=4).backbone
    assert grid4.head[0].in_features == 2 * sam_msnet.DEFAULTS["widths"][-1] * 16
    bad_options = (
        dict(widths=[]), dict(widths=[8, 0]), dict(branches=[3, 3]), dict(grid=[1, 2, 3]),
        dict(use_sam="no"),
    )
    for bad in bad_options:
        with pytest.raises(DrivefxError, match="sam_msnet"):
            build_extractor("sam_msnet", **bad)


# -- classic --------------------------------------------------------------------


def test_nature_cnn_is_sb3_naturecnn():
    from stable_baselines3.common.torch_layers import NatureCNN

    for shape in ((1, 150, 150), (4, 64, 64)):
        ours = build_extractor("nature_cnn", space(*shape), features_dim=256)
        ref = NatureCNN(space(*shape), features_dim=256)
        assert [p.shape for p in ours.backbone.parameters()] == [p.shape for p in ref.cnn.parameters()]
        assert list(ours.backbone.state_dict()) == list(ref.cnn.state_dict())
        assert n_params(ours) == n_params(ref)
        ours.backbone.load_state_dict(ref.cnn.state_dict())
        ours.projection[0].load_state_dict(ref.linear[0].state_dict())
        x = torch.rand(2, *shape)
        torch.testing.assert_close(ours(x), ref(x))


@pytest.mark.parametrize(("channels", "size", "kernel", "stride"),
                         [(1, 150, 8, 4), (4, 64, 8, 4), (1, 85, 8, 4), (3, 31, 4, 2), (2, 20, 6, 3)])
def test_space_to_depth_conv_is_the_strided_conv(channels, size, kernel, stride):
    """Exact in float64 (values and every gradient), crops of sizes the stride does not divide."""
    torch.manual_seed(9)
    x = torch.randn(3, channels, size, size + 3, dtype=torch.float64, requires_grad=True)
    w = torch.randn(5, channels, kernel, kernel, dtype=torch.float64, requires_grad=True)
    b = torch.randn(5, dtype=torch.float64, requires_grad=True)
    got = classic.space_to_depth_conv(x, w, b, stride)
    want = F.conv2d(x, w, b, stride=stride)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(want)
    for a, e in zip(torch.autograd.grad(got, (x, w, b), g), torch.autograd.grad(want, (x, w, b), g),
                    strict=True):
        torch.testing.assert_close(a, e, rtol=1e-12, atol=1e-12)


def test_nature_cnn_stem_runs_space_to_depth_only_under_bf16_autocast_on_cpu():
    torch.manual_seed(10)
    ext = build_extractor("nature_cnn", space(1, 150, 150), features_dim=64)
    stem = ext.backbone[0]
    assert isinstance(stem, classic.StemConv2d) and isinstance(stem, nn.Conv2d)
    x = torch.rand(4, 1, 150, 150, requires_grad=True)
    assert torch.equal(stem(x), nn.Conv2d.forward(stem, x))  # fp32: plain nn.Conv2d
    assert not stem._space_to_depth_applies(x)
    with torch.autocast("cpu", torch.bfloat16):
        assert stem._space_to_depth_applies(x)
        got = stem(x)
        want = nn.Conv2d.forward(stem, x)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), want.float(), rtol=2e-2, atol=2e-2)
    g = torch.randn_like(got.float())
    gw, gb = torch.autograd.grad(got.float(), (stem.weight, stem.bias), g)
    rw, rb = torch.autograd.grad(want.float(), (stem.weight, stem.bias), g)
    assert gw.dtype == torch.float32  # the parameters' gradients stay fp32
    for a, e in ((gw, rw), (gb, rb)):
        torch.testing.assert_close(a, e, rtol=2e-2, atol=2e-2 * e.abs().max().item())


def test_impala_cnn_structure_and_channels():
    ext = build_extractor("impala_cnn")
    stages = ext.backbone.stages
    assert len(stages) == 3
    assert [s.conv.out_channels for s in stages] == [16, 32, 32]
    out = ext.backbone(torch.randn(2, 1, 150, 150))
    assert out.shape == (2, 32, 19, 19) and (out >= 0).all()  # 150 -> 75 -> 38 -> 19, final ReLU
    small = build_extractor("impala_cnn", space(3, 64, 64), channels=(8, 16))
    assert [s.conv.out_channels for s in small.backbone.stages] == [8, 16]
    assert small.backbone(torch.rand(1, 3, 64, 64)).shape == (1, 16, 16, 16)
    with pytest.raises(DrivefxError, match="impala_cnn"):
        build_extractor("impala_cnn", channels="wide")


# -- torchvision ----------------------------------------------------------------

TV = {
    # name: (torchvision builder, first conv key, classifier prefix, features)
    "resnet18": ("resnet18", "conv1.weight", "fc.", 512),
    "mobilenet_v3_small": ("mobilenet_v3_small", "features.0.0.weight", "classifier.", 576),
    "squeezenet1_1": ("squeezenet1_1", "features.0.weight", "classifier.", 512),
}


def _save(state: dict, path) -> None:
    state = {k: v.contiguous() for k, v in state.items()}
    if str(path).endswith(".safetensors"):
        save_file(state, str(path))
    else:
        torch.save(state, path)


def _assert_loaded(backbone: nn.Module, saved: dict, first_conv: str, drop: tuple, in_channels: int):
    own = backbone.state_dict()
    expected = {k: v for k, v in saved.items() if not k.startswith(drop)}
    assert set(own) == set(expected)
    rgb = saved[first_conv]
    if in_channels == 1:
        want = rgb.sum(dim=1, keepdim=True)
    else:
        want = rgb.repeat(1, -(-in_channels // 3), 1, 1)[:, :in_channels] * (3.0 / in_channels)
    torch.testing.assert_close(own[first_conv], want)
    for k, v in expected.items():
        if k != first_conv:
            assert torch.equal(own[k], v), k


@pytest.mark.parametrize(
    "name,fmt,channels",
    [("resnet18", "pth", 1), ("mobilenet_v3_small", "safetensors", 1), ("squeezenet1_1", "pth", 4)],
)
def test_torchvision_full_model_weights_load(tmp_path, name, fmt, channels):
    import torchvision.models

    builder, first, cls, n_out = TV[name]
    full = getattr(torchvision.models, builder)(weights=None)
    with torch.no_grad():  # make every tensor distinguishable from a fresh init
        for p in full.parameters():
            p.add_(torch.randn_like(p))
    saved = full.state_dict()
    path = tmp_path / f"{name}.{fmt}"
    _save(saved, path)
    ext = build_extractor(name, space(channels), pretrained=True, weights=path)
    _assert_loaded(ext.backbone, saved, first, (cls,), channels)
    spec = get_registry().get(name)
    assert spec.pretrained.first_conv == first and spec.pretrained.drop_prefixes == (cls,)
    ext.backbone.eval()
    assert ext.backbone(torch.rand(2, channels, 150, 150)).shape == (2, n_out)


def test_torchvision_metadata_matches_weights_enums(tmp_path, monkeypatch):
    import torchvision.models

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    reg = get_registry()
    for m in torchvision_models.MODELS:
        w = getattr(torchvision.models, m.weights_enum).IMAGENET1K_V1
        spec = reg.get(m.name)
        t = w.transforms()
        assert spec.family == "torchvision"
        assert spec.pretrained.mean == tuple(t.mean) and spec.pretrained.std == tuple(t.std)
        assert spec.pretrained.source == f"torchvision {m.weights_enum}.IMAGENET1K_V1"
        assert spec.adapter.channels == "native" and spec.adapter.native_size == (224, 224)
        cached = tmp_path / "hub" / "checkpoints" / os.path.basename(w.url)
        assert list(spec.pretrained.candidates()) == [str(cached)]


def test_torchvision_weights_found_in_torch_hub_cache(tmp_path, monkeypatch):
    import torchvision.models

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("DRIVEFX_WEIGHTS_DIR", raising=False)
    url = torchvision.models.SqueezeNet1_1_Weights.IMAGENET1K_V1.url
    cache = tmp_path / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    saved = torchvision.models.squeezenet1_1(weights=None).state_dict()
    torch.save(saved, cache / os.path.basename(url))
    ext = build_extractor("squeezenet1_1", pretrained=True)
    assert ext.weights_file == str(cache / os.path.basename(url))
    _assert_loaded(ext.backbone, saved, "features.0.weight", ("classifier.",), 1)


# -- timm -----------------------------------------------------------------------


def test_timm_curated_metadata_matches_timm():
    from timm.models import get_pretrained_cfg

    reg = get_registry()
    assert len(timm_models.CURATED) >= 5
    for m in timm_models.CURATED:
        cfg = get_pretrained_cfg(m.model)
        spec = reg.get(f"timm/{m.model}")
        assert spec.family == "timm"
        assert (m.tag, m.first_conv, m.classifier) == (cfg.tag, cfg.first_conv, cfg.classifier)
        assert spec.pretrained.tag == cfg.tag
        assert spec.pretrained.mean == tuple(cfg.mean) and spec.pretrained.std == tuple(cfg.std)
        assert spec.pretrained.first_conv == cfg.first_conv + ".weight"
        assert spec.pretrained.drop_prefixes == (cfg.classifier + ".",)
        assert list(spec.pretrained.candidates()) == []  # $DRIVEFX_WEIGHTS_DIR only


@pytest.mark.parametrize("model", [m.model for m in timm_models.CURATED])
def test_timm_full_model_weights_load(tmp_path, model):
    import timm

    full = timm.create_model(model, pretrained=False, num_classes=1000)
    with torch.no_grad():
        for p in full.parameters():
            p.add_(torch.randn_like(p))
    saved = full.state_dict()
    fmt = "safetensors" if len(model) % 2 else "pth"
    path = tmp_path / f"w.{fmt}"
    _save(saved, path)
    ext = build_extractor(f"timm/{model}", pretrained=True, weights=path)
    spec = get_registry().get(f"timm/{model}")
    _assert_loaded(ext.backbone, saved, spec.pretrained.first_conv, spec.pretrained.drop_prefixes, 1)


def test_timm_weights_found_in_drivefx_weights_dir(tmp_path, monkeypatch):
    import timm

    monkeypatch.setenv("DRIVEFX_WEIGHTS_DIR", str(tmp_path))
    saved = timm.create_model("lcnet_050", num_classes=1000).state_dict()
    save_file({k: v.contiguous() for k, v in saved.items()}, str(tmp_path / "timm_lcnet_050.safetensors"))
    ext = build_extractor("timm/lcnet_050", space(2, 64, 64), pretrained=True)
    assert ext.weights_file == str(tmp_path / "timm_lcnet_050.safetensors")
    _assert_loaded(ext.backbone, saved, "conv_stem.weight", ("classifier.",), 2)


def test_timm_resolves_any_model_and_rejects_unknown():
    reg = get_registry()
    name = "timm/resnet14t"
    assert name not in reg.names()
    spec = reg.get(name)
    assert spec.name == name and spec.family == "timm" and spec.plugin == "timm"
    assert reg.get(name) is spec  # resolved once, cached
    assert spec.pretrained.first_conv == "conv1.0.weight" and spec.pretrained.drop_prefixes == ("fc.",)
    ext = build_extractor(name, space(4, 64, 64), features_dim=32)
    assert ext(torch.rand(2, 4, 64, 64)).shape == (2, 32)
    tagged = reg.get("timm/resnet18.a1_in1k")
    assert tagged.pretrained.tag == "a1_in1k"

    with pytest.raises(UnknownExtractorError, match="timm/not_a_model"):
        reg.get("timm/not_a_model")
    with pytest.raises(UnknownExtractorError):
        build_extractor("timm/not_a_model")
    assert timm_models.resolve_extractor("resnet18x") is None
    assert timm_models.resolve_extractor("timm/") is None
    assert timm_models.resolve_extractor("timm/ResNet18") is None


def test_timm_fixed_size_model_gets_observation_size():
    spec = get_registry().get("timm/vit_tiny_patch16_224")
    assert spec.factory.fixed_input_size
    ext = build_extractor(spec.name, space(1, 64, 96), features_dim=16)
    assert ext(torch.rand(1, 1, 64, 96)).shape == (1, 16)


def test_listing_imports_neither_timm_nor_torchvision():
    code = (
        "import sys, drivefx_core; names = drivefx_core.get_registry().names(); "
        "assert 'timm/resnet10t' in names and 'resnet18' in names, names; "
        "bad = [m for m in ('timm', 'torchvision') if m in sys.modules]; "
        "assert not bad, bad"
    )
    env = dict(os.environ, DRIVEFX_PLUGINS="sam_msnet,classic,torchvision,timm")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
