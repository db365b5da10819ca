"""Speed options: bf16 autocast, channels_last, "auto" calibration and its cache, threads.

No speed-up is asserted (the test machine is shared and noisy); correctness is:
outputs stay float32, channels_last computes the same function, "auto" measures
once and then reuses its cached decision, and bf16 still learns what fp32 learns.
"""

from __future__ import annotations

import copy
import json
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

from drivefx_core import policy_kwargs
from drivefx_core import speed as speed_mod
from drivefx_core.errors import ConfigError
from drivefx_core.extractor import DrivefxExtractor, build_extractor
from drivefx_core.runtime import decide  # where the speed decisions look their helpers up
from drivefx_core.speed import (
    SPEED_DEFAULTS,
    bf16_supported,
    cpu_bf16_flags,
    resolve_speed,
    set_threads,
    speed_kwargs,
)

SPACE = gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    """Every test gets its own speed cache (never the user's ~/.cache/drivefx)."""
    d = tmp_path / "cache"
    monkeypatch.setenv(speed_mod.CACHE_ENV_VAR, str(d))
    return d


def _pair(**fast):
    torch.manual_seed(0)
    base = build_extractor("nature_cnn", SPACE)
    other = build_extractor("nature_cnn", SPACE, **fast)
    other.load_state_dict(base.state_dict())
    return base, other


def _images(n=8, seed=0):
    return torch.rand((n, *SPACE.shape), generator=torch.Generator().manual_seed(seed))


# -- outputs and numerics -----------------------------------------------------------------


@pytest.mark.parametrize("channels_last", [False, True])
def test_bf16_output_is_float32_and_trains(channels_last):
    base, ext = _pair(precision="bf16", channels_last=channels_last)
    x = _images()
    out = ext(x)
    assert out.dtype == torch.float32
    out.sum().backward()
    grads = [p.grad for p in ext.parameters()]
    assert all(g is not None and g.dtype == torch.float32 for g in grads)
    ref = base(x)
    # bf16 keeps ~3 significant digits: close, not equal
    rel = (out - ref).abs().max() / ref.abs().max().clamp_min(1e-6)
    assert rel < 0.05, float(rel)


def test_bf16_really_runs_the_backbone_in_bf16():
    """A hooked backbone conv computes in bfloat16 and the output differs from fp32's."""
    base, ext = _pair(precision="bf16")
    dtypes = []
    ext.backbone[2].register_forward_hook(lambda mod, inp, out: dtypes.append(out.dtype))
    x = _images()
    out = ext(x)
    assert dtypes == [torch.bfloat16]
    ref = base(x)
    assert not torch.equal(out, ref)  # rounded through bf16: not the fp32 numbers
    assert (out - ref).abs().max() > 1e-4 * ref.abs().max()
    # and the fp32 extractor with the same weights really is fp32
    dtypes.clear()
    base.backbone[2].register_forward_hook(lambda mod, inp, out: dtypes.append(out.dtype))
    base(x)
    assert dtypes == [torch.float32]


def test_channels_last_computes_the_same_function():
    base, ext = _pair(channels_last=True)
    x = _images()
    torch.testing.assert_close(ext(x), base(x), rtol=1e-4, atol=1e-5)
    conv = ext.backbone[0].weight
    assert conv.is_contiguous(memory_format=torch.channels_last)


def test_default_is_the_plain_fp32_path():
    ext = build_extractor("nature_cnn", SPACE)
    assert not ext._fast
    s = ext.speed_settings
    assert (s["precision"], s["channels_last"], s["compile"], s["source"]) == ("fp32", False, False, "explicit")
    assert s["numerics"] == "fp32"
    x = _images(2)
    # every layer runs in float32 on the contiguous input: the forward agrees with a float64
    # copy to float32 rounding (bf16 would be off by ~1e-2, see the bf16 test below)
    seen = []
    for m in ext.backbone.modules():
        if isinstance(m, torch.nn.Conv2d):
            m.register_forward_hook(lambda mod, inp, out: seen.append((inp[0], out)))
    out = ext(x)
    assert seen and all(i.dtype == o.dtype == torch.float32 for i, o in seen)
    assert all(i.is_contiguous() for i, _ in seen)
    ref = copy.deepcopy(ext).double()
    torch.testing.assert_close(out.double(), ref(x.double()), rtol=1e-5, atol=1e-6)


def test_speed_options_validated_up_front():
    with pytest.raises(ConfigError, match="precision='fp16'"):
        DrivefxExtractor(SPACE, extractor="nature_cnn", precision="fp16")
    with pytest.raises(ConfigError, match="channels_last='yes'"):
        policy_kwargs("nature_cnn", channels_last="yes")
    with pytest.raises(ConfigError, match="compile"):
        policy_kwargs("nature_cnn", compile="auto")
    with pytest.raises(ConfigError, match="precision"):
        resolve_speed("nature_cnn", precision="half")
    pk = policy_kwargs("nature_cnn", precision="bf16", channels_last=True)
    assert pk["features_extractor_kwargs"]["precision"] == "bf16"


def test_extractor_with_speed_options_pickles_and_copies():
    ext = build_extractor("nature_cnn", SPACE, precision="bf16", channels_last=True)
    ext(_images(2))
    for clone in (copy.deepcopy(ext), pickle.loads(pickle.dumps(ext))):
        assert clone(_images(2)).dtype == torch.float32


# -- resolve_speed and "auto" -------------------------------------------------------------------


def test_resolve_speed_reports_what_runs():
    s = resolve_speed("nature_cnn", (1, 64, 64), "bf16", True, "cpu")
    assert (s["precision"], s["channels_last"], s["compile"]) == ("bf16", True, False)
    assert s["label"] == "bf16+channels_last"
    assert s["source"] == "explicit" and s["calibration"] is None
    assert s["numerics"].startswith("bf16")
    assert s["requested"] == {"precision": "bf16", "channels_last": True, "compile": False}
    for key in ("device", "device_name", "torch", "cpu_capability", "cpu_bf16_flags", "bf16_supported", "threads"):
        assert key in s
    assert speed_kwargs(s) == {"precision": "bf16", "channels_last": True, "compile": False}
    json.dumps(s)  # recordable as is in a trial's config.json
    assert speed_kwargs(resolve_speed("nature_cnn")) == SPEED_DEFAULTS


def test_auto_calibrates_once_then_reuses_the_cache(cache_dir, monkeypatch):
    monkeypatch.setattr(decide, "CALIBRATION_BATCH", 8)  # small and quick
    monkeypatch.setattr(decide, "CALIBRATION_REPEATS", 1)
    ext = build_extractor("nature_cnn", SPACE, precision="auto", channels_last="auto")
    assert ext.speed_settings is None  # "auto" waits for the input's device
    kw = dict(obs_shape=(1, 64, 64), precision="auto", channels_last="auto", device="cpu",
              extractor_kwargs=ext._speed_build_kwargs)
    first = resolve_speed("nature_cnn", **kw)
    assert first["source"] == "calibrated"
    cal = first["calibration"]
    expected = {"fp32", "fp32+channels_last"}
    if bf16_supported("cpu"):
        expected |= {"bf16", "bf16+channels_last"}
    assert set(cal["obs_per_s"]) == expected
    assert all(v > 0 for v in cal["obs_per_s"].values())
    assert cal["batch_size"] == 8
    assert first["label"] in expected
    data = json.loads((cache_dir / "speed.json").read_text())
    [entry] = data["entries"].values()
    assert entry["key"]["extractor"] == "nature_cnn" and entry["key"]["obs_shape"] == [1, 64, 64]
    assert entry["key"]["torch"] == torch.__version__
    assert entry["key"]["threads"] == torch.get_num_threads()

    def no_calibration(*a, **k):
        raise AssertionError("calibrated again instead of using the cache")

    monkeypatch.setattr(decide, "calibrate", no_calibration)
    again = resolve_speed("nature_cnn", **kw)
    assert again["source"] == "cache"
    assert speed_kwargs(again) == speed_kwargs(first)
    # the extractor's own "auto" resolves at its first forward, from the same cache
    assert ext(_images(2)).dtype == torch.float32
    assert ext.speed_settings["source"] == "cache"
    assert speed_kwargs(ext.speed_settings) == speed_kwargs(first)
    # another shape is another decision; recalibrate=True measures again
    monkeypatch.setattr(decide, "calibrate", lambda *a, **k: {"precision": "fp32", "channels_last": True})
    other = resolve_speed("nature_cnn", **{**kw, "obs_shape": (2, 64, 64)})
    assert other["source"] == "calibrated" and other["channels_last"] is True
    assert resolve_speed("nature_cnn", **kw, recalibrate=True)["source"] == "calibrated"
    assert len(json.loads((cache_dir / "speed.json").read_text())["entries"]) == 2


def test_auto_never_tries_bf16_without_native_support(monkeypatch):
    monkeypatch.setattr(decide, "bf16_supported", lambda device="cpu": False)
    assert speed_mod.candidates("auto", False, "cpu") == [("fp32", False)]
    s = resolve_speed("nature_cnn", (1, 64, 64), "auto", False, "cpu")
    assert s["source"] == "only-candidate" and s["precision"] == "fp32"
    assert speed_mod.candidates("auto", "auto", "cpu") == [("fp32", False), ("fp32", True)]


def test_calibration_keeps_the_baseline_unless_clearly_faster(monkeypatch):
    times = {"fp32": [1.0], "fp32+channels_last": [0.97]}  # 3% faster: within the margin
    monkeypatch.setattr(decide, "interleaved", lambda fns, repeats, device, warmup=1: times)
    cal = speed_mod.calibrate("nature_cnn", (1, 64, 64), [("fp32", False), ("fp32", True)], "cpu", batch_size=4)
    assert (cal["precision"], cal["channels_last"]) == ("fp32", False)
    times["fp32+channels_last"] = [0.5]
    cal = speed_mod.calibrate("nature_cnn", (1, 64, 64), [("fp32", False), ("fp32", True)], "cpu", batch_size=4)
    assert (cal["precision"], cal["channels_last"]) == ("fp32", True)


# -- machine and threads -------------------------------------------------------------------------


def test_cpu_bf16_detection_is_consistent():
    flags = cpu_bf16_flags()
    assert set(flags) <= {"avx512_bf16", "amx_bf16"}
    if flags:
        assert bf16_supported("cpu")
    assert isinstance(speed_mod.cpu_capability(), str)


def test_set_threads_sets_and_returns_previous():
    before = torch.get_num_threads()
    prev = set_threads(1)
    try:
        assert prev["num_threads"] == before
        assert torch.get_num_threads() == 1
        with speed_mod.threads(2):
            assert torch.get_num_threads() == 2
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ConfigError):
        set_threads(-1)


# -- PPO: ortho_init, save/load, and learning in bf16 ------------------------------------------------


class BarEnv(gym.Env):
    """A tiny image task: a bright bar left or right; +1 for steering toward it, else -1.

    One step per episode, so PPO must read the image: the return of a policy
    that ignores it is 0 on average.
    """

    def __init__(self, size: int = 64) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (1, size, size), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.size = size
        self.side = 1

    def new_image(self) -> np.ndarray:
        self.side = int(self.np_random.choice([-1, 1]))
        img = np.zeros((1, self.size, self.size), np.uint8)
        col = self.size // 4 if self.side < 0 else 3 * self.size // 4
        img[0, :, col - 4 : col + 4] = 255
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.new_image(), {}

    def step(self, action):
        reward = 1.0 if float(np.asarray(action).ravel()[0]) * self.side > 0 else -1.0
        return self.new_image(), reward, True, False, {}


def accuracy(model, n: int = 100) -> float:
    env = BarEnv()
    env.reset(seed=12345)
    hits = 0
    for _ in range(n):
        obs = env.new_image()
        action, _ = model.predict(obs, deterministic=True)
        hits += float(action[0]) * env.side > 0
    return hits / n


def _ppo(**speed):
    from stable_baselines3 import PPO

    return PPO("CnnPolicy", BarEnv(), n_steps=128, batch_size=64, n_epochs=4, learning_rate=1e-3,
               seed=0, verbose=0, device="cpu",
               policy_kwargs=policy_kwargs("nature_cnn", features_dim=64, **speed))


@pytest.mark.slow
def test_ppo_with_channels_last_and_bf16_saves_and_loads(tmp_path):
    from stable_baselines3 import PPO

    model = _ppo(precision="bf16", channels_last=True, fused_adam=True)  # ortho_init on NCHW
    model.learn(128)
    assert model.policy.optimizer.defaults["fused"] is True
    ext = model.policy.features_extractor
    assert ext.speed_settings["label"] == "bf16+channels_last"
    assert ext.backbone[0].weight.is_contiguous(memory_format=torch.channels_last)
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    obs = BarEnv().reset(seed=1)[0]
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2, atol=1e-5)
    assert loaded.policy.features_extractor.speed_request["precision"] == "bf16"
    assert loaded.policy.optimizer.defaults["fused"] is True
    assert loaded.policy.optimizer.defaults["eps"] == 1e-5


# -- the optimizer option (fused Adam) -------------------------------------------------------


def test_fused_adam_keeps_sb3_adam_settings_and_is_off_by_default():
    plain, fused = _ppo(), _ppo(fused_adam=True)
    assert not plain.policy.optimizer.defaults.get("fused")
    assert fused.policy.optimizer.defaults["fused"] is True
    for model in (plain, fused):  # SB3's eps survives handing SB3 optimizer_kwargs
        assert model.policy.optimizer.defaults["eps"] == 1e-5
        assert isinstance(model.policy.optimizer, torch.optim.Adam)
    assert "optimizer_kwargs" not in policy_kwargs("nature_cnn")
    with pytest.raises(ConfigError, match="fused_adam"):
        policy_kwargs("nature_cnn", fused_adam="yes")


def test_fused_adam_takes_the_same_steps_as_sb3_adam():
    """Same update up to float rounding: one optimizer step on the same grads, both ways."""
    plain, fused = _ppo(), _ppo(fused_adam=True)
    fused.policy.load_state_dict(plain.policy.state_dict())
    torch.manual_seed(1)
    grads = [torch.randn_like(p) for p in plain.policy.parameters()]
    for model in (plain, fused):
        for p, g in zip(model.policy.parameters(), grads, strict=True):
            p.grad = g.clone()
        model.policy.optimizer.step()
    for a, b in zip(plain.policy.parameters(), fused.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_fused_adam_auto_measures_once_then_uses_the_cache(cache_dir):
    first = resolve_speed("nature_cnn", (1, 64, 64), device="cpu", fused_adam="auto")
    opt = first["optimizer"]
    assert opt["source"] == "measured" and first["fused_adam"] is opt["fused_adam"]
    times = opt["measurement"]["seconds"]
    assert len(times["loop"]) == len(times["fused"]) >= 3 and all(t > 0 for t in times["loop"])
    again = resolve_speed("nature_cnn", (1, 64, 64), device="cpu", fused_adam="auto")
    assert again["optimizer"]["source"] == "cache" and again["fused_adam"] is first["fused_adam"]
    assert again["label"].endswith("+fused_adam") is first["fused_adam"]
    explicit = resolve_speed("nature_cnn", (1, 64, 64), device="cpu", fused_adam=True)
    assert explicit["optimizer"]["source"] == "explicit" and explicit["fused_adam"] is True
    assert speed_mod.policy_speed_kwargs(explicit)["fused_adam"] is True


@pytest.mark.slow
def test_bf16_channels_last_learns_what_fp32_learns():
    """PPO + nature_cnn reaches the same accuracy on the bar task in fp32 and with every
    speed option that changes numerics (bf16 + channels_last + fused Adam)."""
    results = {}
    fast = {"precision": "bf16", "channels_last": True, "fused_adam": True}
    with speed_mod.threads(1):  # fast and steady on a shared 2-core machine
        for name, speed in (("fp32", {}), ("bf16", fast)):
            model = _ppo(**speed)
            before = accuracy(model)
            model.learn(512)
            results[name] = (before, accuracy(model))
    for name, (_before, after) in results.items():
        assert after >= 0.9, (name, results)
    assert abs(results["fp32"][1] - results["bf16"][1]) <= 0.1, results


def test_flatten_of_channels_last_maps_keeps_the_gradient_layout():
    from drivefx_core.extractor import FeatureFlatten

    x = torch.randn(2, 3, 4, 5).contiguous(memory_format=torch.channels_last).requires_grad_(True)
    y = FeatureFlatten()(x)
    assert torch.equal(y, x.detach().flatten(1))
    g = torch.arange(y.numel(), dtype=torch.float32).view_as(y)
    (gx,) = torch.autograd.grad(y, x, g)
    assert torch.equal(gx, g.view(2, 3, 4, 5))
    assert gx.is_contiguous(memory_format=torch.channels_last)
    plain = torch.randn(2, 3, 4, 5, requires_grad=True)  # NCHW: the plain flatten
    assert FeatureFlatten()(plain).grad_fn.name() != "_FlattenKeepingLayoutBackward"
