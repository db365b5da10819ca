"""What a new user meets first (issue #27): ``--help`` speed, the install's metadata, one-line errors."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]


def test_help_imports_no_torch_sb3_or_subcommand():
    """``drivefx --help`` lists every command without importing torch, SB3 or the subcommands."""
    code = (
        "import sys; from drivefx_core.cli.main import cli\n"
        "try:\n    cli(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'stable_baselines3', "
        "'highway_env', 'timm', 'torchvision', 'drivefx_plugins') or m.startswith('drivefx_core.cli.'))\n"
        "print('HEAVY', heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout
    assert "HEAVY ['drivefx_core.cli.main']" in out, out
    for name in ("compare", "list-extractors", "robustness", "check", "bench"):
        assert f"  {name} " in out


def test_help_is_quick():
    """Under 1 s on a quiet machine; here: at most 1 s more than starting Python with click."""
    def wall(args):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *args], capture_output=True, check=True, cwd=ROOT)
        return time.perf_counter() - t0

    base = min(wall(["-c", "import click, gymnasium"]) for _ in range(2))
    help_ = min(wall(["-m", "drivefx_core.cli.main", "--help"]) for _ in range(2))
    assert help_ - base < 1.0, (help_, base)


def test_listed_help_is_each_commands_own():
    """The static list in ``drivefx --help`` says what each command's docstring says."""
    from drivefx_core.cli.main import COMMANDS, cli

    ctx = cli.make_context("drivefx", ["--version"], resilient_parsing=True)
    for name, (_load, short) in COMMANDS.items():
        cmd = cli.get_command(ctx, name)
        assert cmd is not None and cmd.name == name
        assert " ".join(cmd.help.split("\n\n")[0].split()) == short, name


def test_unknown_command_is_a_usage_error_with_suggestion():
    from drivefx_core.cli.main import cli

    res = CliRunner().invoke(cli, ["compar"])
    assert res.exit_code == 2 and "compare" in res.output


def test_pyproject_license_is_spdx_with_files():
    """setuptools deprecates ``license = {text = ...}``: an SPDX string plus license-files."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
    assert all((ROOT / f).is_file() for f in project["license-files"])


@pytest.mark.parametrize("args", [
    ["report", "{long}"],
    ["evaluate", "{long}"],
    ["export", "results/paper-cpu", "{long}"],
    ["compare", "nature_cnn", "--steps", "64", "--seeds", "1", "--no-report", "--out", "{long}"],
])
def test_name_too_long_is_one_line(tmp_path, monkeypatch, args):
    """M03: a path component over 255 bytes is a one-line error, not an OSError traceback."""
    from drivefx_core.cli.main import cli

    monkeypatch.chdir(ROOT)  # results/paper-cpu: the committed study, a real source to export
    long = str(tmp_path / ("a" * 300))
    argv = [a.format(long=long) for a in args]
    res = CliRunner().invoke(cli, argv, catch_exceptions=False)
    assert res.exit_code == 2, res.output
    line = res.output.strip().splitlines()[-1]
    assert "255 bytes" in line and "shorter path" in line, res.output


def test_report_out_empty_is_refused(tmp_path, monkeypatch):
    """R09: ``report --out ''`` wrote six files into the current folder."""
    from drivefx_core.cli.main import cli

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["report", str(ROOT / "results/paper-cpu"), "--out", ""])
    assert res.exit_code == 2 and "--out is empty" in res.output, res.output
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag", ["--max-envs", "--ppo-envs"])
def test_bench_env_counts_are_bounded(flag):
    """BN09: ``bench --max-envs 100000`` started pools of 1, 2, 3, ... processes."""
    from drivefx_core.cli.main import cli

    t0 = time.perf_counter()
    res = CliRunner().invoke(cli, ["bench", "nature_cnn", "--quick", flag, "100000"])
    assert res.exit_code == 2 and f"{flag} 100000 is too many" in res.output, res.output
    assert time.perf_counter() - t0 < 30  # refused before anything is measured


def test_bench_stopped_prints_what_it_measured(monkeypatch):
    """BN09: Ctrl-C during bench threw every measurement away and printed compare's message."""
    import drivefx_core.measure.bench as engine
    from drivefx_core.cli.main import cli

    def fake_env(scenario, n, steps, repeats=1):
        if n == 2:
            raise KeyboardInterrupt
        return {"n_envs": n, "vec_env": "DummyVecEnv", "steps_per_s": 123.4}

    monkeypatch.setattr(engine, "env_throughput", fake_env)
    monkeypatch.setattr(engine, "bench_extractor", lambda *a, **k: {
        "extractor": "nature_cnn", "speed_label": "fp32", "params": 1, "flops": 1, "latency_ms": 1.0,
        "train_obs_per_s": 1.0})
    monkeypatch.setattr(engine, "resolve_speed", lambda *a, **k: {})
    res = CliRunner().invoke(cli, ["bench", "nature_cnn", "--no-ppo", "--no-memory", "--max-envs", "3"])
    assert res.exit_code == 130, res.output
    assert "123.4" in res.output  # the x1 measurement is shown
    assert "finished trials" not in res.output and "measurements taken so far" in res.output
