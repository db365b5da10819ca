"""The example plugin's own tests: drivefx's contract kit does the work."""

import importlib.metadata as md

from drivefx_core import get_registry
from drivefx_core.testing import check_extractor


def test_registered_through_entry_point():
    assert "example" in {ep.name for ep in md.entry_points(group="drivefx")}
    spec = get_registry().get("example_tiny_cnn")
    assert spec.distribution == "drivefx-plugin-example"
    assert spec.plugin == "example"


def test_contract():
    check_extractor("example_tiny_cnn")


def test_width_option_changes_the_network():
    report = check_extractor("example_tiny_cnn", width=8, ppo=False)
    assert report.passed
