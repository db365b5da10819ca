"""The example plugin's own tests.

The contract itself needs no test here: drivefx's pytest plugin adds
``drivefx-contract[example_tiny_cnn]`` because pyproject.toml sets
``drivefx_contract = "auto"`` (or run ``pytest --drivefx-contract``).
"""

import importlib.metadata as md

from drivefx_core import get_registry
from drivefx_core.testing import check_extractor


def test_registered_through_entry_point():
    assert "example" in {ep.name for ep in md.entry_points(group="drivefx")}
    spec = get_registry().get("example_tiny_cnn")
    assert spec.distribution == "drivefx-plugin-example"
    assert spec.plugin == "example"


def test_each_extractor_fits_a_small_features_dim(drivefx_extractor_name):
    # drivefx_extractor_name runs this once per extractor this distribution registers
    check_extractor(drivefx_extractor_name, features_dim=16, ppo=False)


def test_width_option_changes_the_network():
    report = check_extractor("example_tiny_cnn", width=8, ppo=False)
    assert report.passed
