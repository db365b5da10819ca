"""``drivefx list-extractors / describe / plugins`` through the installed console script."""

from __future__ import annotations

import json
import os

from tests.conftest import assert_one_line_error, make_plugin_dist, run_cli
from tests.test_registry import BUILTINS, GOOD

TIMM_CURATED_MIN = 5


def test_list_extractors_json_has_every_builtin_and_the_example_plugin():
    proc = run_cli("list-extractors", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["name"]: r for r in json.loads(proc.stdout)}
    assert BUILTINS | {"example_tiny_cnn"} <= set(rows)
    assert sum(n.startswith("timm/") for n in rows) >= TIMM_CURATED_MIN
    for row in rows.values():
        assert {"name", "family", "plugin", "params", "pretrained", "status"} <= set(row)
        assert row["status"] == "ok" and row["params"] > 0
    assert rows["resnet18"]["pretrained"] == "imagenet"
    assert rows["sam_msnet"]["pretrained"] is None
    assert rows["example_tiny_cnn"]["plugin"] == "example"


def test_list_extractors_filters_with_fnmatch():
    proc = run_cli("list-extractors", "sam*", "--json")
    names = {r["name"] for r in json.loads(proc.stdout)}
    assert names == {n for n in BUILTINS if n.startswith("sam")}
    table = run_cli("list-extractors", "resnet*")
    assert "resnet18" in table.stdout and "sam_msnet" not in table.stdout


def test_broken_and_duplicate_plugins_are_shown_not_fatal(tmp_path):
    site = tmp_path / "site"
    make_plugin_dist(site, "drivefx-broken", "drivefx_broken", "raise ImportError('needs libfoo')\n")
    make_plugin_dist(site, "drivefx-dup-a", "dup_a", GOOD.format(name="twin"))
    make_plugin_dist(site, "drivefx-dup-b", "dup_b", GOOD.format(name="twin"))
    env = {"PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    listing = run_cli("list-extractors", "--json", env=env)
    assert listing.returncode == 0 and "Traceback" not in listing.stderr
    status = {r["name"]: r["status"] for r in json.loads(listing.stdout)}
    assert status["drivefx_broken:*"].startswith("broken") and "needs libfoo" in status["drivefx_broken:*"]
    assert status["twin"] == "duplicate: registered by dup_a and dup_b"
    assert status["nature_cnn"] == "ok"
    plugins = {p["name"]: p for p in json.loads(run_cli("plugins", "--json", env=env).stdout)}
    assert plugins["drivefx_broken"]["broken"] and "needs libfoo" in plugins["drivefx_broken"]["error"]
    assert plugins["torchvision"]["hooks"] == ["register_extractors"]
    assert plugins["example"]["distribution"] == "drivefx-plugin-example"
    assert_one_line_error(run_cli("describe", "twin", env=env), "'dup_a' and 'dup_b'")
    assert_one_line_error(run_cli("describe", "from_broken", env=env), "drivefx_broken", "needs libfoo")


def test_unknown_extractor_is_one_line_with_suggestion():
    assert_one_line_error(run_cli("describe", "resnet19"), "unknown extractor 'resnet19'", "Did you mean")


def test_describe_shows_adapter_layers_params_and_flops():
    proc = run_cli("describe", "sam_msnet")
    assert proc.returncode == 0, proc.stderr
    for needle in ("adapter", "uint8 -> float", "params:", "FLOPs per observation", "backbone"):
        assert needle in proc.stdout


def test_plugins_shows_a_misspelt_hook_as_broken_with_the_right_name(tmp_path):
    from tests.test_registry import MISSPELT

    site = tmp_path / "site"
    make_plugin_dist(site, "drivefx-misspelt", "drivefx_misspelt", MISSPELT)
    env = {"PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = run_cli("plugins", "--json", env=env)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr
    plugins = {p["name"]: p for p in json.loads(proc.stdout)}
    bad = plugins["drivefx_misspelt"]
    assert bad["broken"] and "'register_extractor'" in bad["error"] and "'register_extractors'" in bad["error"]
    assert not plugins["example"]["broken"] and not plugins["classic"]["broken"]
    table = run_cli("plugins", env={**env, "COLUMNS": "400"})
    assert table.returncode == 0 and "broken: unknown hook 'register_extractor'" in table.stdout
