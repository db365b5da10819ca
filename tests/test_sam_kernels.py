"""sam_msnet's C++ CPU kernels (drivefx_plugins/csrc/sam_block.cpp) against the formula.

The kernels are compiled here for real (torch.utils.cpp_extension; ~15 s the
first time on a machine, then cached). They must give the paper's block,
``maxpool2x2(f * (1 + sigmoid(conv7([mean_c f; max_c f]))))``, with the same
gradient routing as autograd on ties, in every dtype and layout the network
meets; and ``DRIVEFX_SAM_KERNEL`` must choose between them and the torch ops.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings

import pytest
import torch
import torch.nn.functional as F

from drivefx_core import ConfigError
from drivefx_plugins import sam_autograd, sam_kernels, sam_msnet
from drivefx_plugins.sam_msnet import SamBlock, SamMsNet

#: what building the kernels needs (ninja comes with drivefx's dependencies; the compiler does not)
TOOLCHAIN = {"C++ compiler": shutil.which("c++") or shutil.which("g++"), "ninja": shutil.which("ninja")}


def require_toolchain() -> None:
    """Skip where the kernels cannot be built; under ``CI`` fail instead: CI must test them."""
    missing = [name for name, path in TOOLCHAIN.items() if path is None]
    if missing:
        why = f"no {' and no '.join(missing)} on PATH: the kernels cannot be built here"
        if os.environ.get("CI"):
            pytest.fail(f"{why}; CI must build them (install g++; ninja is a drivefx dependency)")
        pytest.skip(f"{why} (the torch ops are used)")


SHAPES = [(2, 8, 12, 10), (3, 4, 11, 9), (2, 16, 7, 7), (1, 3, 5, 6)]


@pytest.fixture(scope="module")
def ops():
    require_toolchain()
    mp = pytest.MonkeyPatch()
    mp.setenv(sam_kernels.ENV_VAR, "cpp")
    try:
        yield sam_kernels.cpu_ops()
    finally:
        mp.undo()


def reference(f, w, b):
    """The block formula in plain autograd ops (relu left out: it is outside the node)."""
    pooled = torch.cat([f.mean(1, keepdim=True), f.max(1, keepdim=True).values], 1)
    a = torch.sigmoid(F.conv2d(pooled, w, b, padding=w.shape[-1] // 2))
    return F.max_pool2d(f + f * a, 2)


def cpp(ops):
    return lambda f, w, b: sam_autograd._AttendAndPoolCpu.apply(f, w, b, ops)


def attention_weights(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = (torch.randn(1, 2, 7, 7, generator=g, dtype=torch.float64) * 0.3).to(dtype)
    b = torch.randn(1, generator=g, dtype=torch.float64).to(dtype)
    return w.requires_grad_(True), b.requires_grad_(True)


def grads(fn, f, w, b, g):
    f = f.detach().clone().requires_grad_(True)
    out = fn(f, w, b)
    return (out, *torch.autograd.grad(out, (f, w, b), g))


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_kernels_match_the_formula_with_ties_in_float64(ops, shape, channels_last):
    """Integer maps tie in the channel max and in the pool: values and routing must match."""
    torch.manual_seed(1)
    f = torch.randint(-2, 3, shape).double()
    if channels_last:
        f = f.contiguous(memory_format=torch.channels_last)
    w, b = attention_weights()
    g = torch.randn(shape[0], shape[1], shape[2] // 2, shape[3] // 2, dtype=torch.float64)
    got, want = grads(cpp(ops), f, w, b, g), grads(reference, f, w, b, g)
    for x, y in zip(got, want, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
    # the layout comes back as it went in (output and input gradient)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    assert got[0].is_contiguous(memory_format=layout) and got[1].is_contiguous(memory_format=layout)


@pytest.mark.parametrize("shape", [(2, 3, 5, 6), (1, 2, 7, 7), (2, 4, 6, 4)])
def test_kernels_pass_gradcheck(ops, shape):
    torch.manual_seed(2)
    f = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    w, b = attention_weights(seed=2)
    assert torch.autograd.gradcheck(cpp(ops), (f, w, b))


@pytest.mark.parametrize("channels_last", [False, True])
def test_kernels_match_the_torch_ops_in_float32(ops, channels_last):
    torch.manual_seed(3)
    f = torch.randn(4, 8, 30, 28)
    if channels_last:
        f = f.contiguous(memory_format=torch.channels_last)
    w, b = attention_weights(torch.float32, seed=3)
    g = torch.randn(4, 8, 15, 14)
    got = grads(cpp(ops), f, w, b, g)
    want = grads(sam_autograd._AttendAndPool.apply, f, w, b, g)
    for x, y in zip(got, want, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_kernels_in_half_precision_are_as_close_to_float64_as_the_torch_ops(ops, dtype):
    """Same rounding points as torch; sums kept in float, so no further from the exact block."""
    torch.manual_seed(4)
    f = torch.randn(4, 8, 24, 20).to(dtype)
    w, b = attention_weights(dtype, seed=4)
    g = torch.randn(4, 8, 12, 10).to(dtype)
    exact = grads(reference, f.double(), w.detach().double().requires_grad_(True),
                  b.detach().double().requires_grad_(True), g.double())
    mine = grads(cpp(ops), f, w, b, g)
    torch_ops = grads(sam_autograd._AttendAndPool.apply, f, w, b, g)
    for name, e, m, t in zip(("out", "f", "w", "b"), exact, mine, torch_ops, strict=True):
        assert m.dtype == dtype, name
        err_mine = (m.double() - e).abs().max().item()
        err_torch = (t.double() - e).abs().max().item()
        scale = e.abs().max().item()
        assert err_mine <= 1.5 * err_torch + 1e-3 * scale, (name, err_mine, err_torch)


def test_float32_maps_under_bf16_autocast_stay_float32(ops):
    """A float32 map reaching the block inside autocast (e.g. a user's own autocast policy)."""
    torch.manual_seed(8)
    f = torch.randn(2, 8, 12, 12)
    w, b = attention_weights(torch.float32, seed=8)
    with torch.autocast("cpu", torch.bfloat16):
        out = sam_autograd._attend_and_pool(f, w, b)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, sam_autograd._AttendAndPool.apply(f, w, b))


def test_kernels_propagate_nan_like_the_torch_ops(ops):
    torch.manual_seed(5)
    f = torch.randn(2, 4, 8, 8, dtype=torch.float64)
    f[0, 1, 2, 3] = float("nan")  # channel max and pool both see it
    f[1, :, 5, 5] = float("nan")
    w, b = attention_weights(seed=5)
    got = cpp(ops)(f, w, b)
    want = reference(f, w, b)
    assert torch.equal(torch.isnan(got), torch.isnan(want))
    torch.testing.assert_close(got[~torch.isnan(got)], want[~torch.isnan(want)])


def test_kernels_reject_misshaped_inputs_with_a_message(ops):
    f = torch.randn(2, 4, 8, 8)
    with pytest.raises(RuntimeError, match="drivefx_sam: a must have shape"):
        ops.attend_pool(f, torch.rand(2, 1, 8, 7))
    with pytest.raises(RuntimeError, match="must be contiguous"):
        ops.mean_max(f.transpose(2, 3))


def _node(out: torch.Tensor) -> str:
    return type(out.grad_fn.next_functions[0][0]).__name__  # relu's input: the fused node


def test_block_uses_the_kernels_and_the_mode_switches_them_off(ops, monkeypatch):
    torch.manual_seed(6)
    block = SamBlock(1, 8, 7, use_sam=True)
    x = torch.rand(2, 1, 20, 20)
    fast = block(x)
    assert _node(fast) == "_AttendAndPoolCpuBackward"
    monkeypatch.setenv(sam_kernels.ENV_VAR, "torch")
    slow = block(x)
    assert _node(slow) == "_AttendAndPoolBackward"
    assert sam_kernels.status() == {"mode": "torch", "kernel": "torch", "error": None}
    torch.testing.assert_close(fast, slow)
    monkeypatch.setenv(sam_kernels.ENV_VAR, "fast")
    with pytest.raises(ConfigError, match="DRIVEFX_SAM_KERNEL='fast' is not one of auto, cpp, torch"):
        block(x)


def test_network_trains_the_same_with_kernels_and_torch_ops(ops, monkeypatch):
    """The whole sam_msnet, bf16 + channels_last (the speed options): same loss and gradients."""
    torch.manual_seed(7)
    net = SamMsNet(1, 32, height=40, width=40, **sam_msnet.DEFAULTS).to(memory_format=torch.channels_last)
    x = torch.rand(3, 1, 40, 40).contiguous(memory_format=torch.channels_last)

    def step():
        net.zero_grad(set_to_none=True)
        with torch.autocast("cpu", torch.bfloat16):
            loss = net(x).float().square().mean()
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in net.parameters()]

    loss_cpp, grads_cpp = step()
    monkeypatch.setenv(sam_kernels.ENV_VAR, "torch")
    loss_torch, grads_torch = step()
    torch.testing.assert_close(loss_cpp, loss_torch, rtol=2e-2, atol=1e-3)
    for a, b in zip(grads_cpp, grads_torch, strict=True):
        torch.testing.assert_close(a, b, rtol=5e-2, atol=5e-2 * b.abs().max().item() + 1e-6)


def test_a_finished_build_loads_without_the_toolchain(ops, tmp_path):
    """A later process loads the built library directly: no compiler, no ninja, no build lock."""
    name, build_dir, _, key = sam_kernels._build_spec()
    assert json.loads((build_dir / "drivefx-build.json").read_text())["key"] == key
    assert "torch" + torch.__version__ in build_dir.name and name in build_dir.name
    env = dict(os.environ, PATH=str(tmp_path), DRIVEFX_SAM_KERNEL="cpp")  # neither g++ nor ninja
    code = "from drivefx_plugins import sam_kernels; assert sam_kernels.cpu_ops() is not None"
    subprocess.run([sys.executable, "-c", code], env=env, timeout=300, check=True)


def test_a_failed_build_falls_back_with_one_warning_or_fails_when_required(tmp_path, monkeypatch):
    """A real build failure: a source that does not compile (or no toolchain at all), not a mock.

    Needs neither compiler nor ninja: without them the build fails too, the same way for drivefx.
    """
    broken = tmp_path / "broken.cpp"
    broken.write_text('#error "drivefx test: this source does not compile"\n')
    monkeypatch.setattr(sam_kernels, "SOURCE", broken)
    monkeypatch.setattr(sam_kernels, "BUILD_NAME", f"drivefx_sam_broken_{tmp_path.name}")
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    monkeypatch.setattr(sam_kernels, "_built", {})
    monkeypatch.setenv(sam_kernels.ENV_VAR, "auto")
    with pytest.warns(RuntimeWarning, match="C\\+\\+ CPU kernels did not build .*DRIVEFX_SAM_KERNEL=torch"):
        assert sam_kernels.cpu_ops() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once: not again
        out = SamBlock(1, 4, 3, use_sam=True)(torch.rand(1, 1, 8, 8))
    assert _node(out) == "_AttendAndPoolBackward"
    assert sam_kernels.status()["kernel"] == "torch" and sam_kernels.status()["error"]
    monkeypatch.setenv(sam_kernels.ENV_VAR, "cpp")
    with pytest.raises(RuntimeError, match="DRIVEFX_SAM_KERNEL=cpp but its C\\+\\+ CPU kernels did not build"):
        sam_kernels.cpu_ops()


def test_torch_mode_never_builds_or_loads_the_kernels(tmp_path):
    """DRIVEFX_SAM_KERNEL=torch: a whole sam_msnet trains a step and nothing is built or loaded."""
    ext_dir = tmp_path / "torch_extensions"
    code = (
        "import sys, torch\n"
        "from drivefx_plugins import sam_kernels, sam_msnet\n"
        "net = sam_msnet.SamMsNet(1, 16, height=32, width=32, **sam_msnet.DEFAULTS)\n"
        "net(torch.rand(2, 1, 32, 32)).square().mean().backward()\n"
        "assert sam_kernels.cpu_ops() is None and sam_kernels._built == {}, sam_kernels._built\n"
        "assert not hasattr(torch.ops.drivefx_sam, 'attend_pool'), 'kernels loaded'\n"
        "print(sam_kernels.status())\n"
    )
    env = dict(os.environ, DRIVEFX_SAM_KERNEL="torch", TORCH_EXTENSIONS_DIR=str(ext_dir))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "'kernel': 'torch'" in proc.stdout
    assert not ext_dir.exists() or not any(ext_dir.rglob("*")), sorted(ext_dir.rglob("*"))


def test_pip_installed_ninja_is_found_without_an_activated_environment(tmp_path, monkeypatch):
    """drivefx depends on pip's ``ninja``; torch looks for it on PATH, where it may not be."""
    import sysconfig

    scripts = tmp_path / "venv-bin"
    scripts.mkdir()
    fake = scripts / "ninja"
    fake.write_text("#!/bin/sh\necho 1.13.2\n")
    fake.chmod(0o755)
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))  # a shell where the environment is not activated
    real_get_path = sysconfig.get_path
    monkeypatch.setattr(sysconfig, "get_path",
                        lambda name, *a, **k: str(scripts) if name == "scripts" else real_get_path(name, *a, **k))
    sam_kernels._pip_ninja_on_path()
    assert os.environ["PATH"].split(os.pathsep) == [str(empty), str(scripts)]
    assert shutil.which("ninja") == str(fake)
    assert subprocess.run(["ninja", "--version"], capture_output=True, text=True).stdout.strip() == "1.13.2"
    sam_kernels._pip_ninja_on_path()  # found now: PATH left alone
    assert os.environ["PATH"].split(os.pathsep) == [str(empty), str(scripts)]
