"""``drivefx bench`` and drivefx_core.measure.bench: every number is measured and well-formed.

Tiny budgets throughout; no speed is asserted, only that measurements are
positive, complete and that bad input is refused before anything runs.
"""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from benchmarks.ratio_helpers import ppo_update_fn
from drivefx_core import policy_kwargs
from drivefx_core.cli.main import cli
from drivefx_core.errors import UnknownExtractorError
from drivefx_core.measure import bench


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("DRIVEFX_CACHE_DIR", str(tmp_path / "cache"))


def test_resolve_names_defaults_patterns_and_errors():
    assert bench.resolve_names() == list(bench.DEFAULT_EXTRACTORS)
    sam = bench.resolve_names(["sam_msnet*", "sam_msnet"])
    assert sam[0] == "sam_msnet" and len(sam) == len(set(sam)) >= 2
    with pytest.raises(UnknownExtractorError, match="unknown extractor 'resnet19'.*Did you mean"):
        bench.resolve_names(["nature_cnn", "resnet19"])
    with pytest.raises(UnknownExtractorError, match="no extractor matches 'zz\\*'"):
        bench.resolve_names(["zz*"])


def test_scenario_obs_shape():
    assert bench.scenario_obs_shape("paper") == (1, 150, 150)
    assert bench.scenario_obs_shape("paper", stack_size=4) == (4, 150, 150)


def test_bench_extractor_measures_everything():
    from tests.test_introspect import nature_cnn_by_hand

    row = bench.bench_extractor("nature_cnn", (1, 64, 64), device="cpu", repeats=1)
    assert (row["params"], row["flops"]) == nature_cnn_by_hand(1, 64, 256)  # conv/linear formula
    assert row["latency_ms"] > 0 and row["train_obs_per_s"] > 0
    assert row["speed_label"] == "fp32"
    mem = row["memory"]
    assert "error" not in mem, mem
    assert mem["train_peak_mb"] > 0 and mem["peak_rss_mb"] >= mem["train_peak_mb"]


def test_env_throughput_drivefx_and_stock():
    ours = bench.env_throughput("paper", 1, 10)
    stock = bench.env_throughput("paper", 1, 10, stock=True)
    for r in (ours, stock):
        assert r["steps"] == 10 and r["steps_per_s"] > 0 and r["vec_env"] == "DummyVecEnv"
    env_id, cfg = bench.stock_config("paper")
    assert env_id == "racetrack-v1"
    assert cfg["observation"]["type"] == "GrayscaleObservation"
    assert tuple(cfg["observation"]["observation_shape"]) == (150, 150)
    assert "opponents_range" not in cfg


def test_ppo_throughput_and_update_timing():
    r = bench.ppo_throughput("nature_cnn", "paper", rollout=16, n_epochs=1, device="cpu")
    assert r["timed_steps"] == 16 and r["steps_per_s"] > 0
    assert 0 < r["rollout_seconds"] < r["seconds"]
    fn, model = ppo_update_fn((1, 64, 64), policy_kwargs("nature_cnn"), samples=64, device="cpu")
    fn()
    fn()
    assert model._n_updates == 2


def test_cli_json(tmp_path):
    out = tmp_path / "b.json"
    res = CliRunner().invoke(cli, [
        "bench", "nature_cnn", "--quick", "--repeats", "1", "--no-memory", "--max-envs", "1",
        "--ppo-rollout", "16", "--precision", "bf16", "--channels-last", "true", "--json", "--out", str(out),
    ])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data == json.loads(out.read_text())
    [row] = data["extractors"]
    assert row["speed_label"] == "bf16+channels_last"
    assert row["speed_settings"]["numerics"].startswith("bf16")
    assert data["env"][0]["steps_per_s"] > 0
    assert data["ppo"][0]["speed"]["precision"] == "bf16"
    assert data["machine"]["device"] == "cpu"


def test_cli_tables():
    res = CliRunner().invoke(cli, ["bench", "nature_cnn", "--quick", "--repeats", "1", "--no-env", "--no-ppo"])
    assert res.exit_code == 0, res.output
    assert "nature_cnn" in res.stdout and "train" in res.stdout


@pytest.mark.parametrize("args, needle", [
    (["nosuch"], "unknown extractor 'nosuch'"),
    (["nature_cnn", "--scenario", "nope"], "nope"),
    (["nature_cnn", "--repeats", "0"], "--repeats=0"),
])
def test_cli_refuses_bad_input_in_one_line(args, needle):
    res = CliRunner().invoke(cli, ["bench", *args, "--quick"])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.output
