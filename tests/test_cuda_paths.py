"""The CUDA code paths: speed options, sam_msnet's torch-op block, fused Adam, calibration.

The tests marked ``cuda`` need a CUDA device and are skipped elsewhere;
``benchmarks/gpu_check.sh`` runs this file on a GPU machine. The others run
everywhere: they pin, on the CPU, the properties the CUDA paths rely on.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from drivefx_core.extractor import build_extractor
from drivefx_plugins import sam_autograd, sam_msnet
from drivefx_plugins.classic import StemConv2d

PAPER = ("sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18", "nature_cnn")

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _attention_weights(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(1, 2, 7, 7, generator=gen) * 0.2, torch.randn(1, generator=gen) * 0.1


# -- everywhere ----------------------------------------------------------------------


def test_torch_op_block_computes_in_its_input_dtype_under_autocast():
    """Autocast's op lists must not reach inside the fused block (CUDA's runs ``sum`` in fp32,
    which would leave a float32 map beside bf16 gradients in its backward): a float32 map
    inside CPU bf16 autocast gives exactly the float32 result and gradients."""
    torch.manual_seed(3)
    f = torch.randn(2, 8, 12, 12)
    w, b = _attention_weights(3)
    g = torch.randn(2, 8, 6, 6)

    def run(autocast: bool):
        ff, ww, bb = (t.clone().requires_grad_(True) for t in (f, w, b))
        with torch.autocast("cpu", torch.bfloat16, enabled=autocast):
            out = sam_autograd._AttendAndPool.apply(ff, ww, bb)
        out.backward(g)
        return out, ff.grad, ww.grad, bb.grad

    for got, want in zip(run(True), run(False), strict=True):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_module_path_attention_computes_in_its_input_dtype_under_autocast():
    """The hooked path (attention maps for reports): the same property for SpatialAttention."""
    torch.manual_seed(4)
    sam = sam_msnet.SpatialAttention()
    x = torch.randn(2, 8, 10, 10)
    with torch.autocast("cpu", torch.bfloat16):
        got = sam(x)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, sam(x), rtol=0, atol=0)


# -- on a CUDA device ------------------------------------------------------------------


@cuda
def test_sam_msnet_torch_ops_on_cuda_match_the_cpu(monkeypatch):
    """fp32 on CUDA (torch ops: the C++ kernels are CPU-only) against the CPU's torch ops."""
    monkeypatch.setenv("DRIVEFX_SAM_KERNEL", "torch")
    # torch lets cuDNN run fp32 convolutions in TF32 by default (10-bit mantissa): true fp32 here
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    torch.manual_seed(0)
    cpu = build_extractor("sam_msnet")
    gpu = copy.deepcopy(cpu).cuda()
    x = torch.rand(4, 1, 150, 150)
    outs = []
    for model, xx in ((cpu, x), (gpu, x.cuda())):
        out = model(xx)
        out.pow(2).mean().backward()
        outs.append((out.detach().cpu(), [p.grad.detach().cpu() for p in model.parameters()]))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-4, atol=1e-5)
    for g_gpu, g_cpu in zip(outs[1][1], outs[0][1], strict=True):
        torch.testing.assert_close(g_gpu, g_cpu, rtol=1e-3, atol=1e-5)
    assert gpu.runtime_info() == {"sam_block": "torch"}


@cuda
@pytest.mark.parametrize("name", PAPER)
def test_bf16_channels_last_fused_adam_train_on_cuda(name):
    """Each paper backbone trains on CUDA with bf16 autocast, channels_last and fused Adam:
    fp32 features, finite gradients, parameters that move, close to the fp32 forward."""
    from drivefx_core.speed import train_step_fn

    torch.manual_seed(1)
    ref = build_extractor(name).cuda().eval()
    fast = build_extractor(name, precision="bf16", channels_last=True)
    fast.load_state_dict(ref.state_dict())
    fast = fast.cuda().eval()
    x = torch.rand(8, 1, 150, 150, device="cuda")
    with torch.no_grad():
        want, got = ref(x), fast(x)
    assert got.dtype == torch.float32
    settings = fast.speed_settings
    assert settings["device"] == "cuda" and settings["label"] == "bf16+channels_last"
    rel = (got - want).norm() / want.norm().clamp_min(1e-6)
    assert rel < 0.1, rel  # bf16 keeps ~3 significant digits per layer
    before = [p.detach().clone() for p in fast.parameters()]
    step = train_step_fn(fast, "cuda", 16, (1, 150, 150), fused_adam=True)
    step()
    torch.cuda.synchronize()
    assert all(torch.isfinite(p).all() for p in fast.parameters())
    assert any(not torch.equal(a, p) for a, p in zip(before, fast.parameters(), strict=True))


@cuda
def test_auto_speed_is_measured_on_cuda(tmp_path, monkeypatch):
    from drivefx_core.speed import resolve_speed

    monkeypatch.setenv("DRIVEFX_CACHE_DIR", str(tmp_path))
    s = resolve_speed("nature_cnn", (1, 150, 150), "auto", "auto", "cuda", fused_adam="auto",
                      repeats=2)
    assert s["source"] == "calibrated" and s["device"] == "cuda"
    assert s["precision"] in ("fp32", "bf16") and isinstance(s["channels_last"], bool)
    assert s["optimizer"]["source"] == "measured" and isinstance(s["fused_adam"], bool)
    again = resolve_speed("nature_cnn", (1, 150, 150), "auto", "auto", "cuda", fused_adam="auto")
    assert again["source"] == "cache" and again["label"] == s["label"]


@cuda
def test_ppo_with_fused_adam_updates_on_cuda():
    """SB3 builds its Adam before moving the policy: fused Adam must still step on CUDA."""
    from benchmarks.ratio_helpers import ppo_update_fn
    from drivefx_core.extractor import policy_kwargs

    pk = policy_kwargs("nature_cnn", fused_adam=True, precision="bf16")
    fn, model = ppo_update_fn((1, 150, 150), pk, samples=128, device="cuda")
    assert model.policy.optimizer.defaults["fused"] is True
    before = [p.detach().clone() for p in model.policy.parameters()]
    fn()
    torch.cuda.synchronize()
    params = list(model.policy.parameters())
    assert all(p.device.type == "cuda" and torch.isfinite(p).all() for p in params)
    assert any(not torch.equal(a, p) for a, p in zip(before, params, strict=True))


@cuda
def test_stem_conv_is_a_plain_conv_on_cuda():
    """The space-to-depth rewrite is for CPU bf16 only; on CUDA the stem is nn.Conv2d."""
    torch.manual_seed(2)
    stem = StemConv2d(1, 32, kernel_size=8, stride=4).cuda()
    x = torch.rand(4, 1, 150, 150, device="cuda")
    with torch.autocast("cuda", torch.bfloat16):
        got = stem(x)
        want = F.conv2d(x, stem.weight, stem.bias, stride=4)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
