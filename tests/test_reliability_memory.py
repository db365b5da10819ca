"""Every size a user can type is bounded by what this machine can hold (drivefx_core.memory).

The bound is the memory free now, not a fixed number: the same request is planned
on a machine with room and refused, in one line naming the setting, the need, what
is free and the fix, on one without. Most cases pin "free memory" to a few GiB so
they refuse the same way on any machine; the first ones use the real machine with
requests no machine holds (they used to take all memory until the kernel killed
the process).
"""

from __future__ import annotations

import time

import pytest

from drivefx_core import memory
from drivefx_core.errors import ConfigError
from tests.tiny_studies import invoke_cli, set_args

GiB = 1 << 30
TINY = [
    "ppo.n_steps=64",
    "ppo.n_epochs=1",
    "eval.episodes=1",
    "eval.freq=0",
    "env.config.duration=5",
    "env.config.observation.observation_shape=[64, 64]",
    "train.torch_threads=1",
    "extractor.features_dim=32",
]


_sets, _invoke = set_args, invoke_cli  # tests/tiny_studies.py


def _refused(res, *needles: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert "Traceback" not in res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    assert "of memory, and this machine has" in lines[0] and " GiB free; " in lines[0], lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture
def free(monkeypatch):
    """Pin the memory this machine reports free (bytes)."""
    def pin(n: int) -> None:
        monkeypatch.setattr(memory, "available_bytes", lambda: n)
    return pin


# -- the real machine: requests no machine holds are refused before any allocation

@pytest.mark.parametrize(("args", "needles"), [
    (["describe", "nature_cnn", "--size", "100000"], ["describe --stack 1 --size 100000",
                                                      "pass a smaller --size or --stack"]),
    (["describe", "nature_cnn", "--stack", "1000000", "--size", "150"], ["--stack 1000000"]),
])
def test_describe_sizes_beyond_the_machine_are_one_line(args, needles):
    t0 = time.monotonic()
    _refused(_invoke(*args), *needles)
    assert time.monotonic() - t0 < 30


def test_an_observation_beyond_the_machine_is_one_line(tmp_path):
    res = _invoke("train", "nature_cnn", "--steps", "64", "--out", str(tmp_path / "t"), *_sets(TINY),
                  "--set", "env.config.observation.observation_shape=[100000, 100000]")
    _refused(res, "observation_shape=[100000, 100000] with stack_size=1", "pass a smaller observation_shape")
    assert not (tmp_path / "t").exists()


# -- pinned free memory: the same request fits one machine, not another

@pytest.mark.parametrize(("setting", "needles"), [
    ("env.config.observation.observation_shape=[20000, 20000]", ["observation_shape=[20000, 20000]"]),
    ("env.stack_size=20000", ["stack_size=20000"]),
])
def test_frames_are_checked_before_highway_env_allocates_them(tmp_path, free, setting, needles):
    free(2 * GiB)
    t0 = time.monotonic()
    res = _invoke("compare", "nature_cnn", "--steps", "64", "--seeds", "1", "--out", str(tmp_path / "s"),
                  *_sets(TINY), "--set", setting)
    _refused(res, *needles, "2.00 GiB free")
    assert time.monotonic() - t0 < 60 and not (tmp_path / "s").exists()


@pytest.mark.parametrize(("sets", "needles"), [
    # SB3's rollout buffer: 8192 x 4 x 256 x 256 uint8 = 2 GiB
    (["env.stack_size=4", "env.config.observation.observation_shape=[256, 256]", "ppo.n_steps=8192"],
     ["4 frame(s) of 256x256 px", "ppo.n_steps=8192", "the rollout buffer holds n_steps x n_envs"]),
    (["train.n_envs=64"], ["train.n_envs=64"]),  # 64 env worker processes
    (["ppo.n_steps=2048", "ppo.batch_size=2048",
      "env.config.observation.observation_shape=[512, 512]"], ["ppo.batch_size=2048"]),
])
def test_training_sizes_are_bounded_by_free_memory(tmp_path, free, sets, needles):
    from drivefx_core.study import plan_train

    args = ["--steps", "16384", "--out", str(tmp_path / "t"), *_sets(TINY), *_sets(sets)]
    free(64 * GiB)  # a big machine plans it
    plan_train("nature_cnn", steps=16384, out=tmp_path / "t", sets=[*TINY, *sets])
    free(2 * GiB)  # a small one refuses it before anything is written
    _refused(_invoke("train", "nature_cnn", *args), *needles, "2.00 GiB free")
    assert not (tmp_path / "t" / "status.json").exists()


def test_jobs_multiply_the_need(tmp_path, free):
    free(3 * GiB)
    args = ["compare", "nature_cnn", "--steps", "64", "--seeds", "8", "--out", str(tmp_path / "s"), *_sets(TINY)]
    line = _refused(_invoke(*args, "--jobs", "8"), "in 8 trials at once (--jobs 8)", "or run fewer --jobs")
    assert "3.00 GiB free" in line
    from drivefx_core.study import plan_study

    plan_study(["nature_cnn"], steps=64, seeds=8, out=tmp_path / "s", sets=TINY, jobs=2)  # two fit
    # --jobs larger than the trials: only as many run at once as there are trials
    plan_study(["nature_cnn"], steps=64, seeds=2, out=tmp_path / "s2", sets=TINY, jobs=8)


# -- the helper itself

def test_available_bytes_is_meminfo_lowered_by_a_cgroup_limit(monkeypatch):
    with open("/proc/meminfo") as fh:
        avail = next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("MemAvailable:"))
    monkeypatch.setattr(memory, "_cgroup_room", lambda: None)
    assert abs(memory.available_bytes() - avail) < 512 * 1024 * 1024  # the same figure, read again
    monkeypatch.setattr(memory, "_cgroup_room", lambda: 123 * 1024 * 1024)
    assert memory.available_bytes() == 123 * 1024 * 1024  # a container's limit counts
    monkeypatch.setattr(memory, "_meminfo_available", lambda: None)
    monkeypatch.setattr(memory, "_cgroup_room", lambda: None)
    assert memory.available_bytes() > 0  # os.sysconf's free pages


def test_check_fits_says_what_why_and_the_fix():
    memory.check_fits("x", 10 * GiB, "fix it", free=11 * GiB)  # fits
    with pytest.raises(ConfigError) as info:
        memory.check_fits("--size 9", 12.5 * GiB, "pass a smaller --size", free=2 * GiB)
    assert str(info.value) == ("--size 9 needs about 12.5 GiB of memory, and this machine has "
                               "2.00 GiB free; pass a smaller --size.")


def test_the_estimates_follow_the_sizes():
    one = memory.trial_bytes((4, 64, 64), n_envs=1, n_steps=512, batch_size=64)
    # the paper-cpu protocol: well under a GiB per trial (measured RSS 0.8-0.95 GiB)
    assert 0.6 * GiB < one < 1.0 * GiB
    # the rollout buffer is n_steps x n_envs observations (uint8 frames)
    more = memory.trial_bytes((4, 64, 64), n_envs=1, n_steps=1024, batch_size=64)
    assert more - one == 512 * 4 * 64 * 64
    # a minibatch is at most the rollout
    assert memory.trial_bytes((4, 64, 64), n_envs=1, n_steps=64, batch_size=10**9) == \
        memory.trial_bytes((4, 64, 64), n_envs=1, n_steps=64, batch_size=64)
    # every env worker is a process
    assert memory.trial_bytes((4, 64, 64), n_envs=3, n_steps=512, batch_size=64) - \
        memory.trial_bytes((4, 64, 64), n_envs=2, n_steps=512, batch_size=64) > memory.ENV_WORKER_BYTES


def test_a_network_beyond_the_machine_is_counted_not_built(tmp_path, free):
    """features_dim=3,000,000 makes nature_cnn's last layer 3 billion parameters (46 GiB to
    train): counted on the meta device and refused, never allocated."""
    free(8 * GiB)
    t0 = time.monotonic()
    res = _invoke("compare", "nature_cnn", "--steps", "64", "--seeds", "1", "--out", str(tmp_path / "s"),
                  *_sets(TINY), "--set", "extractor.features_dim=3000000")
    _refused(res, "extractor 'nature_cnn' with features_dim=3000000 (3,075,071,840 parameters)",
             "lower extractor.features_dim")
    assert time.monotonic() - t0 < 60
    free(64 * GiB)  # counted the same way, it fits a big machine (planned, not trained)
    from drivefx_core.study import check_model_memory

    check_model_memory("nature_cnn", {"features_dim": 3_000_000}, _space())


def _space():
    import gymnasium as gym
    import numpy as np

    return gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)
