"""``drivefx check``: the contract kit from the installed console script."""

from __future__ import annotations

import json
import os

from tests.conftest import assert_one_line_error, make_plugin_dist, run_cli
from tests.plugin_sources import BAD_PAIR, FAILS_TO_IMPORT, GOOD_PAIR
from tests.test_registry import BUILTINS

SAM = sorted(n for n in BUILTINS if n.startswith("sam"))


def test_check_sam_and_the_example_plugin_passes_and_prints_the_table():
    proc = run_cli("check", "sam*", "example_tiny_cnn", env={"COLUMNS": "120"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith("│")]
    assert sorted(r.split("│")[1].strip() for r in rows) == sorted([*SAM, "example_tiny_cnn"])
    for row in rows:  # four checks (the signal check included), each passed with its time
        assert row.count("pass ") == 4 and "FAIL" not in row, row
    assert "ppo learn" in proc.stdout and f"{len(SAM) + 1} passed, 0 failed" in proc.stdout


def test_a_broken_extractor_or_plugin_makes_it_exit_1(tmp_path):
    site = tmp_path / "site"
    make_plugin_dist(site, "drivefx-thirdparty", "drivefx_thirdparty", GOOD_PAIR)
    make_plugin_dist(site, "drivefx-thirdparty-bad", "drivefx_thirdparty_bad", BAD_PAIR)
    make_plugin_dist(site, "drivefx-broken", "drivefx_broken", FAILS_TO_IMPORT)
    env = {"PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "COLUMNS": "200"}

    proc = run_cli("check", "tp_*", "drivefx_broken:*", "--no-ppo", "--json", env=env)
    assert proc.returncode == 1, proc.stderr
    rows = {r["extractor"]: r for r in json.loads(proc.stdout)}
    assert list(rows) == ["tp_explodes", "tp_halfused", "tp_small", "tp_wide", "drivefx_broken:*"]
    assert rows["tp_small"]["passed"] and rows["tp_wide"]["passed"]
    assert [c["check"] for c in rows["tp_small"]["checks"]] == [
        "forward/backward/batch (1, 150, 150)",
        "forward/backward/batch (4, 150, 150)",
        "signal on paper frames",
    ]
    halfused = rows["tp_halfused"]["checks"][0]
    assert not halfused["passed"] and halfused["seconds"] > 0
    assert halfused["message"].startswith(
        "extractor 'tp_halfused' fails 'gradients (1, 150, 150)': 2 trainable"
    )
    explodes = rows["tp_explodes"]["checks"][0]
    assert "RuntimeError: factory boom" in explodes["message"]
    assert explodes["raised_at"].endswith("in explodes")
    assert "needs libfoo" in rows["drivefx_broken:*"]["load_error"]

    table = run_cli("check", "tp_halfused", "tp_small", "--no-ppo", env=env)
    assert table.returncode == 1 and "Traceback" not in table.stderr
    assert "FAIL extractor 'tp_halfused' fails 'gradients (1, 150, 150)'" in table.stdout
    assert "1 passed, 1 failed" in table.stdout


def test_unknown_names_are_one_line_errors():
    assert_one_line_error(
        run_cli("check", "resnet19"), "unknown extractor 'resnet19'", "Did you mean"
    )
    assert_one_line_error(
        run_cli("check", "zz*"), "no extractor matches 'zz*'", "drivefx list-extractors"
    )
