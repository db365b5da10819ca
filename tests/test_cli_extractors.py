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


def test_parameter_counts_are_kept_per_version_of_the_plugin_code(plugin_path, tmp_path, monkeypatch):
    """list-extractors counts each network once per version of its factory's file (params.json)."""
    import sys

    import drivefx_core.cli.extractors as cli_extractors
    from drivefx_core.cli.extractors import PARAMS_CACHE_FILE
    from drivefx_core.registry import reset_registry

    monkeypatch.setenv("DRIVEFX_CACHE_DIR", str(tmp_path / "cache"))
    make_plugin_dist(plugin_path, "drivefx-cached", "drivefx_cached", GOOD.format(name="cached_net"))
    reset_registry()
    count = cli_extractors._count_params
    try:
        first = cli_extractors.extractor_rows("cached_net")[0]["params"]
        fresh = cli_extractors._count_params("cached_net")
        assert first == fresh > 0
        assert "cached_net" in (tmp_path / "cache" / PARAMS_CACHE_FILE).read_text()

        def built(_name):
            raise AssertionError("counted again although its code did not change")

        monkeypatch.setattr(cli_extractors, "_count_params", built)
        assert cli_extractors.extractor_rows("cached_net")[0]["params"] == first
        # the plugin's file changes (8 output channels, not 4): counted again, the new count
        source = plugin_path / "drivefx_cached.py"
        source.write_text(source.read_text().replace("nn.Conv2d(ctx.in_channels, 4, 8, 8)",
                                                     "nn.Conv2d(ctx.in_channels, 8, 8, 8)"))
        st = source.stat()
        os.utime(source, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        sys.modules.pop("drivefx_cached", None)
        reset_registry()
        monkeypatch.setattr(cli_extractors, "_count_params", count)
        second = cli_extractors.extractor_rows("cached_net")[0]["params"]
        assert second == cli_extractors._count_params("cached_net") != first
    finally:
        sys.modules.pop("drivefx_cached", None)
        reset_registry()
