"""Inputs that used to crash, run on meaninglessly or surprise: each is one line now.

Every case is checked through the real CLI (in-process, ``CliRunner``): exit
status 2, one ``Error:`` line, no traceback, and nothing trained or measured.
The full-disk case runs a real compare on a small tmpfs (needs mount rights;
skipped elsewhere).

Which test covers which case of issue #11, and how each fails on the code before
the work: the table at the end of docs/interruption-and-repair.md.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.tiny_studies import invoke_cli, set_args

TINY = [
    "ppo.n_steps=64",
    "ppo.n_epochs=1",
    "eval.episodes=1",
    "eval.freq=0",
    "env.config.duration=5",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=64",
    "train.torch_threads=1",
    "extractor.features_dim=32",
]


_sets, _invoke = set_args, invoke_cli  # tests/tiny_studies.py


def _one_line_error(res, *needles: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert "Traceback" not in res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.mark.parametrize(
    ("setting", "needles"),
    [
        ("env.config.duration=-5", ["config['duration']=-5", "(0, 86400]"]),
        ("env.config.duration=abc", ["config['duration']='abc'"]),
        ("env.config.observation.observation_shape=[64]", ["observation_shape", "two integers"]),
        ("env.config.observation.observation_shape=64", ["observation_shape", "two integers"]),
        ("env.config.observation.observation_shape=[4, 64]", ["at least 8 pixels"]),
        ("env.config.observation.observation_shape=[100000, 100000]", ["needs about", "GiB free"]),
        ("env.config.action.type=DiscreteMetaAction", ["not supported by scenario 'paper'",
                                                       "ContinuousAction"]),
        ("env.config.action.type=Banana", ["'Banana' is not supported"]),
        ("env.config.policy_frequency=0", ["policy_frequency"]),
    ],
)
def test_env_config_values_are_checked_before_training(tmp_path, setting, needles):
    res = _invoke("train", "nature_cnn", "--steps", "64", "--out", str(tmp_path / "t"),
                  *_sets(TINY), "--set", setting)
    _one_line_error(res, *needles)
    assert not (tmp_path / "t" / "status.json").exists()


def test_a_config_file_that_is_not_utf8_is_one_line(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"[ppo]\nn_steps = 64  # caf\xe9\n")
    res = _invoke("train", "nature_cnn", "--out", str(tmp_path / "t"), "--config", str(path))
    _one_line_error(res, "is not UTF-8 text", "byte 0xe9 on line 2", "save it as UTF-8")


def test_yaml_errors_say_where(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("env:\n  scenario: paper\n  config: [1, 2\nppo: {}\n")
    res = _invoke("train", "nature_cnn", "--out", str(tmp_path / "t"), "--config", str(path))
    _one_line_error(res, "is not valid yaml", "but got ':' (at line 4, column 4)")


@pytest.mark.parametrize(("args", "needle"), [
    (["--stack", "0"], "--stack must be a positive integer"),
    (["--stack", "-2"], "--stack must be a positive integer"),
    (["--size", "100000"], "--stack 1 --size 100000 needs about"),  # test_reliability_memory.py
    (["--size", "2"], "--size must be an integer of at least 8 pixels"),
])
def test_describe_sizes_are_bounded(args, needle):
    _one_line_error(_invoke("describe", "nature_cnn", *args), needle)


def test_bench_device_and_out_are_checked_before_measuring(tmp_path):
    t0 = time.monotonic()
    _one_line_error(_invoke("bench", "nature_cnn", "--quick", "--device", "banana"),
                    "--device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got 'banana'")
    _one_line_error(_invoke("bench", "nature_cnn", "--quick", "--out", str(tmp_path / "no" / "b.json")),
                    "does not exist; create it")
    _one_line_error(_invoke("bench", "nature_cnn", "--quick", "--out", str(tmp_path)), "is a folder")
    assert time.monotonic() - t0 < 30  # refused before any measurement


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_refused_not_run_on_the_cpu(tmp_path):
    res = _invoke("compare", "nature_cnn", "--steps", "64", "--seeds", "1", "--out", str(tmp_path / "s"),
                  *_sets(TINY), "--set", "ppo.device=cuda")
    _one_line_error(res, "ppo.device='cuda' but torch sees no CUDA GPU", "use 'auto' or 'cpu'")
    _one_line_error(_invoke("bench", "nature_cnn", "--quick", "--device", "cuda:0"), "no CUDA GPU")


def test_an_unknown_plugin_name_is_shown_not_silently_hiding_everything(monkeypatch):
    from drivefx_core.registry import reset_registry

    monkeypatch.setenv("DRIVEFX_PLUGINS", "drivefx-buitlins")
    reset_registry()
    try:
        res = _invoke("list-extractors", "--json")
        assert res.exit_code == 0, res.output
        rows = json.loads(res.stdout)
        [row] = [r for r in rows if "DRIVEFX_PLUGINS" in r["status"]]
        assert "'drivefx-buitlins'" in row["status"] and "Installed:" in row["status"]
        err = _one_line_error(_invoke("describe", "nature_cnn"), "unknown extractor 'nature_cnn'")
        assert "DRIVEFX_PLUGINS names 'drivefx-buitlins'" in err
    finally:
        monkeypatch.delenv("DRIVEFX_PLUGINS")
        reset_registry()


@pytest.mark.parametrize("command", ["train", "compare"])
def test_an_empty_out_is_refused(tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    _one_line_error(_invoke(command, "nature_cnn", "--steps", "64", "--out", ""), "--out is empty")
    assert list(tmp_path.iterdir()) == []


def test_steps_are_bounded_and_notices_show_exact_integers(tmp_path):
    _one_line_error(_invoke("train", "nature_cnn", "--steps", "100000000000000000000001",
                            "--out", str(tmp_path / "t")),
                    "train.steps (--steps) must be a positive integer up to 10,000,000,000")
    from drivefx_core.config import Config, resolve_rollout

    _, notices = resolve_rollout(Config.from_dict({"train": {"steps": 9_999_999_999}}))
    assert "train.steps=9,999,999,999 becomes 10,000,001,024 steps (4,882,813 rollouts of 2,048)" in notices[-1]


def test_the_seed_range_error_names_the_seeds(tmp_path):
    _one_line_error(_invoke("compare", "nature_cnn", "--steps", "64", "--seeds", "1001",
                            "--out", str(tmp_path / "s")), "gives seeds 0..1000")
    _one_line_error(_invoke("compare", "nature_cnn", "--steps", "64", "--set", "study.seeds=5",
                            "--set", "study.first_seed=998", "--out", str(tmp_path / "s")),
                    "study.first_seed=998 with study.seeds=5", "gives seeds 998..1002")


@pytest.mark.parametrize("kind", ["random bytes", "pickled objects", "another architecture"])
def test_bad_weight_files_are_found_at_planning(tmp_path, kind):
    path = tmp_path / "w.pth"
    if kind == "random bytes":
        path.write_bytes(os.urandom(4096))
    elif kind == "pickled objects":
        torch.save({"conv1.weight": torch.zeros(1), "config": Path("x")}, path)
    else:
        torch.save(torch.nn.Linear(3, 2).state_dict(), path)
    out = tmp_path / "s"
    res = _invoke("compare", "resnet18", "--steps", "64", "--seeds", "1", "--out", str(out), *_sets(TINY),
                  "--set", f"extractor.weights={path}", "--set", "extractor.pretrained=true")
    line = _one_line_error(res, str(path))
    assert "weights_only" not in line and "arbitrary code" not in line
    if kind == "another architecture":
        assert "does not fit 'resnet18'" in line
    assert not out.exists() or not any(out.rglob("status.json"))  # found before any trial


_HOLD_LOCK = """
import sys, time
from pathlib import Path
from drivefx_core.study import study_lock
with study_lock(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(120)
"""


def test_a_lock_of_a_pid_that_is_not_the_run_does_not_block(tmp_path):
    """Only a live drivefx run locks a study: not any live pid, not any live Python."""
    from drivefx_core.errors import ConfigError
    from drivefx_core.provenance import atomic_write_json
    from drivefx_core.study import LOCK_FILE, _host, plan_study, write_study_record

    def process_start(pid: int) -> str:  # field 22 of /proc/PID/stat: start time in clock ticks
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]

    out = tmp_path / "s"
    write_study_record(plan_study(["nature_cnn"], steps=64, seeds=1, out=out, sets=TINY))

    def plan():
        return plan_study(["nature_cnn"], steps=64, seeds=1, out=out, sets=TINY)

    others = [subprocess.Popen(["sleep", "120"]),  # alive, on this host, and not drivefx
              subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])]  # Python, not drivefx
    try:
        for other in others:
            for lock in ({"pid": other.pid, "host": _host()},  # an older lock: no start time
                         {"pid": other.pid, "host": _host(), "started": "1"},  # a reused pid
                         {"pid": other.pid, "host": _host(), "started": process_start(other.pid)},
                         {"pid": other.pid, "host": _host(), "started": process_start(other.pid),
                          "flock": True}):  # a lock no run holds
                atomic_write_json(out / LOCK_FILE, lock)
                plan()  # not refused
        # a live drivefx run holding the lock still refuses, whatever pid the file names
        holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdout=subprocess.PIPE,
                                  text=True)
        try:
            assert holder.stdout.readline().strip() == "held"
            with pytest.raises(ConfigError, match=f"being run by another drivefx process \\(pid {holder.pid}\\)"):
                plan()
            lock = json.loads((out / LOCK_FILE).read_text())
            assert lock["pid"] == holder.pid and lock["flock"] is True
        finally:
            holder.kill()
            holder.wait()
        # killed (SIGKILL: no cleanup), its lock file stays and no longer blocks
        assert (out / LOCK_FILE).exists()
        plan()
    finally:
        for other in others:
            other.kill()
            other.wait()


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs: room for two checkpoints of the tiny model, not a third."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if shutil.which("mount") is None or subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True
    ).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs mount rights)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_is_one_line_and_loses_nothing(small_disk):
    out = small_disk / "study"
    exe = Path(sys.executable).with_name("drivefx")
    args = [str(exe), "compare", "nature_cnn", "--steps", "320", "--seeds", "1", "--out", str(out),
            "--no-report", "--no-progress", *_sets(TINY), "--set", "train.keep_checkpoints=3"]
    env = {**os.environ, "DRIVEFX_NO_PROGRESS": "1", "SDL_VIDEODRIVER": "offscreen"}
    proc = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no space left" in lines[0] and "rerun the same command" in lines[0], lines
    trial = out / "nature_cnn" / "seed_0"
    status = json.loads((trial / "status.json").read_text())
    assert status["state"] == "failed" and "no space left" in status["error"]
    saved = sorted(trial.glob("checkpoints/step_*.zip"))
    assert saved and not list(trial.glob("checkpoints/.*.tmp*"))  # whole checkpoints, no debris
    # room again: the same command resumes from the last checkpoint
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    proc = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    status = json.loads((trial / "status.json").read_text())
    assert status["state"] == "done" and status["resumed_from"] >= 64
