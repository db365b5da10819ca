"""benchmarks/gpu_check.sh and gpu_check.py: the skip without CUDA, step limits, the report."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time

import pytest
import torch

from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("gpu_check", REPO / "benchmarks" / "gpu_check.py")
gpu_check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_check)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is here: the check would run")
def test_script_skips_clearly_without_cuda(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "GPU_CHECK_SITE": str(tmp_path / "site")}
    env.pop("GPU_CHECK_DEVICE", None)
    proc = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_check.sh")], capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "SKIP: no CUDA device (torch.cuda.is_available() is False)"
    assert not (tmp_path / "site").exists()  # nothing installed


def test_steps_are_recorded_ok_failed_timeout_and_not_run(tmp_path):
    # every limit a quarter of its nominal value (the slow step: 4 s; the shortest a step may
    # be given: 3.75 s), so the test waits seconds, not the minutes a device check would
    chk = gpu_check.Check("cpu", budget=60, work=tmp_path, log_path=tmp_path / "log", scale=0.25)
    py = sys.executable
    ok = chk.run("ok", [py, "-c", "print('hello')"], 30)
    bad = chk.run("bad", [py, "-c", "import sys; print('line 1'); print('boom'); sys.exit(3)"], 30)
    t0 = time.monotonic()
    slow = chk.run("slow", [py, "-c", "import time; print('started', flush=True); time.sleep(60)"], 16)
    assert time.monotonic() - t0 < 15  # killed at its limit, not waited for
    assert (ok["status"], ok["rc"]) == ("ok", 0)
    assert bad["status"] == "failed" and bad["reason"] == "exit status 3" and bad["tail"][-1] == "boom"
    assert slow["status"] == "timeout" and slow["tail"] == ["started"] and slow["limit_s"] == 4
    chk.deadline = time.monotonic() + 8  # the budget nearly spent (3 s after the 5 s margin): not started
    late = chk.run("late", [py, "-c", "print(1)"], 30)
    assert late["status"] == "not run" and "budget" in late["reason"]
    assert [s["name"] for s in chk.steps] == ["ok", "bad", "slow", "late"]
    assert "boom" in (tmp_path / "log").read_text()


def test_a_killed_step_returns_even_if_another_session_holds_its_pipe(tmp_path):
    """Ray starts its daemons in sessions of their own; they must not hang the check."""
    chk = gpu_check.Check("cpu", budget=120, work=tmp_path, log_path=tmp_path / "log", scale=0.25)
    code = ("import subprocess, time; subprocess.Popen(['setsid', 'sleep', '25']); "
            "print('started', flush=True); time.sleep(60)")
    t0 = time.monotonic()
    rec = chk.run("held", [sys.executable, "-c", code], 16)  # killed after 4 s
    assert time.monotonic() - t0 < 24  # before the grandchild's sleep ends
    assert rec["status"] == "timeout"


def _bench(label: str, ppo: dict[str, float], train: dict[str, float]) -> dict:
    return {
        "extractors": [{"extractor": k, "speed_label": label, "latency_ms": 1.0, "train_obs_per_s": v,
                        "memory": {"train_peak_mb": 10.0}} for k, v in train.items()],
        "ppo": [{"extractor": k, "steps_per_s": v} for k, v in ppo.items()],
        "env": [{"n_envs": 1, "steps_per_s": 400.0}],
    }


def test_report_rows_ratios_and_study_cost():
    paper = gpu_check.PAPER
    fp32 = _bench("fp32", dict.fromkeys(paper, 100.0), dict.fromkeys(paper, 1000.0))
    auto = _bench("bf16", dict.fromkeys(paper, 200.0), dict.fromkeys(paper, 3000.0))
    many = _bench("bf16", {**dict.fromkeys(paper, 500.0), "resnet18": 150.0}, {})
    steps = {"bench_fp32": {"result": fp32}, "bench_auto": {"result": auto},
             "bench_8envs": {"result": many}}
    rows = gpu_check.bench_rows(steps)
    assert [r["extractor"] for r in rows] == list(paper)
    assert rows[0]["train_ratio"] == 3.0 and rows[0]["ppo_ratio"] == 2.0
    cost = gpu_check.study_cost(rows)
    # the fastest measured rate per backbone: 500 (8 envs), resnet18 200 (1 env)
    assert cost["steps_per_s"] == {"sam_msnet": 500.0, "mobilenet_v3_small": 500.0,
                                   "squeezenet1_1": 500.0, "resnet18": 200.0}
    # sam_msnet 3 trials, the others 6 (from scratch and pretrained), 5M steps each
    want = (3 * 5e6 / 500 + 6 * 5e6 / 500 * 2 + 6 * 5e6 / 200) / 3600
    assert cost["hours_one_after_another"] == round(want, 1) and cost["trials"] == 21
    report = {"card": "x", "dry_run": False, "started": "now", "command": "c", "seconds": 1.0,
              "budget_s": 420.0, "device": {"device_name": "Some GPU"}, "bench": rows,
              "study_cost": cost, "steps": [{"name": "bench_fp32", "status": "ok", "seconds": 3.0},
                                            {"name": "ray", "status": "failed", "reason": "exit status 1",
                                             "tail": ["Traceback", "Error: x"]}],
              "steps_by_name": steps}
    md = gpu_check.markdown(report)
    assert md.startswith("# gpu_check on Some GPU")
    assert "| sam_msnet | bf16 | 1.00 | 1.00 | 1000.0 | 3000.0 | 3.00x |" in md
    assert "### ray: failed (exit status 1)" in md and "Error: x" in md
    assert "1 env(s) 400" in md
    assert gpu_check.study_cost(rows[:3]) is None  # a backbone missing: no total
    assert gpu_check.slug("NVIDIA H100 80GB HBM3") == "nvidia-h100-80gb-hbm3"


def test_entry_points_by_hand_match_pyproject(tmp_path):
    """gpu_check.sh's fallback where pip cannot build drivefx: the same entry points, a working script."""
    import tomllib

    info = gpu_check.register_entry_points(tmp_path)
    text = (info / "entry_points.txt").read_text()
    proj = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    for name, target in proj["entry-points"]["drivefx"].items():
        assert f"{name} = {target}" in text
    assert "[console_scripts]\ndrivefx = drivefx_core.cli.main:cli" in text
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{REPO}"}
    proc = subprocess.run([str(tmp_path / "bin" / "drivefx"), "--version"], capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == 0 and "drivefx" in proc.stdout, proc.stderr
