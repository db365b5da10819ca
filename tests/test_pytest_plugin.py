"""drivefx's pytest plugin (``pytest --drivefx-contract``) in a project outside this repository.

Each test makes a fresh project folder with pytester (under the temporary
directory, not in the checkout) holding real third-party plugin distributions
(dist-info with a ``drivefx`` entry point, found through PYTHONPATH), and runs
pytest on it in a subprocess, as a plugin author's CI would.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import make_plugin_dist
from tests.plugin_sources import BAD_PAIR, FAILS_TO_IMPORT, GOOD_PAIR

pytest_plugins = ["pytester"]

# `make test` installs drivefx (pip install -e), so pytest finds the plugin through its
# pytest11 entry point. A venv whose drivefx was installed before the entry point existed
# loads the same module with -p; test_the_plugin_comes_through_its_entry_point needs the real one.
ENTRY_POINT = any(ep.value == "drivefx_pytest" for ep in md.entry_points(group="pytest11"))
LOAD = [] if ENTRY_POINT else ["-p", "drivefx_pytest"]


def _pytest(pytester: pytest.Pytester, *args: str, timeout: float = 300) -> pytest.RunResult:
    # runpytest_subprocess puts the project folder on PYTHONPATH: distributions written there are installed
    return pytester.runpytest_subprocess(*LOAD, "-p", "no:cacheprovider", *args, timeout=timeout)


@pytest.fixture
def project(pytester: pytest.Pytester) -> pytest.Pytester:
    """A plugin author's checkout: its distribution ``drivefx-thirdparty`` (two good extractors) is installed."""
    pytester.makeini("[pytest]\n")
    make_plugin_dist(pytester.path, "drivefx-thirdparty", "drivefx_thirdparty", GOOD_PAIR)
    return pytester


@pytest.mark.skipif(
    not ENTRY_POINT,
    reason="drivefx is installed without its pytest11 entry point: pip install -e .",
)
def test_the_plugin_comes_through_its_entry_point(pytester):
    pytester.makepyfile(
        test_plugin_loaded="""
        def test_loaded(request):
            assert request.config.pluginmanager.has_plugin("drivefx_pytest")
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)


def test_without_the_option_nothing_of_drivefx_is_collected_or_imported(project):
    project.makepyfile(
        test_light="""
        import sys

        def test_start_up_stays_light():
            heavy = [m for m in ("torch", "drivefx_core", "stable_baselines3") if m in sys.modules]
            assert not heavy, heavy
        """
    )
    result = _pytest(project, "-v")
    result.assert_outcomes(passed=1)
    assert "drivefx-contract" not in result.stdout.str()


def test_contract_over_the_plugin_under_test_passes_and_the_fixture_follows_it(project):
    project.makepyfile(
        **{
            "tests/test_own": """
            def test_own(drivefx_extractor_name):
                assert drivefx_extractor_name.startswith("tp_")
            """
        }
    )
    # a bare option before a path: the path stays a path (argparse would take it as PATTERN)
    result = _pytest(project, "--drivefx-contract", "tests", "-v")
    result.assert_outcomes(passed=4)
    result.stdout.fnmatch_lines(
        [
            "drivefx-contract[[]tp_small[]] PASSED*",
            "drivefx-contract[[]tp_wide[]] PASSED*",
            "tests/test_own.py::test_own[[]tp_small[]] PASSED*",
            "tests/test_own.py::test_own[[]tp_wide[]] PASSED*",
        ]
    )
    # only the distribution under test: not the built-ins, not the installed example plugin
    assert "nature_cnn" not in result.stdout.str() and "example_tiny_cnn" not in result.stdout.str()


def test_broken_extractors_and_plugins_fail_with_the_kits_message(project):
    make_plugin_dist(project.path, "drivefx-thirdparty-bad", "drivefx_thirdparty_bad", BAD_PAIR)
    make_plugin_dist(project.path, "drivefx-broken", "drivefx_broken", FAILS_TO_IMPORT)
    result = _pytest(project, "--drivefx-contract", "-k", "not tp_wide")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.assert_outcomes(passed=1, failed=3, deselected=1)
    out = result.stdout.str()
    result.stdout.fnmatch_lines(
        [
            "*_ drivefx-contract[[]tp_halfused[]] _*",
            "extractor 'tp_halfused' fails 'gradients (1, 150, 150)': 2 trainable parameters get no "
            "gradient, e.g. backbone.unused.weight",
            "extractor 'tp_halfused' fails 'gradients (4, 150, 150)': *",
        ]
    )
    # an exception in the plugin's own code: the kit's line, then where it was raised
    result.stdout.fnmatch_lines(
        [
            "extractor 'tp_explodes' fails 'forward/backward/batch (1, 150, 150)': RuntimeError: factory boom",
            "  (raised at *drivefx_thirdparty_bad.py:* in explodes)",
        ]
    )
    result.stdout.fnmatch_lines(
        [
            "*_ drivefx-contract[[]drivefx_broken:[*][]] _*",
            "plugin 'drivefx_broken' * is broken: *needs libfoo*",
        ]
    )
    assert "Traceback" not in out and "drivefx_core" not in out  # no internal frames


def test_selection_by_pattern_by_pyproject_name_and_by_ini(project, tmp_path, monkeypatch):
    # installed normally (outside the checkout): its pyproject.toml names it
    elsewhere = tmp_path / "site-packages"
    make_plugin_dist(
        elsewhere, "drivefx-elsewhere", "drivefx_elsewhere", GOOD_PAIR.replace("tp_", "far_")
    )
    monkeypatch.setenv("PYTHONPATH", f"{elsewhere}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    (project.path / "tox.ini").unlink()  # makeini writes tox.ini
    project.makepyprojecttoml('[project]\nname = "drivefx_Elsewhere"\n')
    by_name = _pytest(project, "--drivefx-contract", "--co", "-q")
    # the named distribution, and the one whose code is in the checkout
    by_name.stdout.fnmatch_lines(
        [
            "drivefx-contract[[]far_small[]]",
            "drivefx-contract[[]far_wide[]]",
            "drivefx-contract[[]tp_small[]]",
            "drivefx-contract[[]tp_wide[]]",
            "4 tests collected*",
        ]
    )

    project.makeini("[pytest]\ndrivefx_contract = tp_w*, nature_cnn\n")
    by_ini = _pytest(project, "--co", "-q")
    by_ini.stdout.fnmatch_lines(
        ["drivefx-contract[[]nature_cnn[]]", "drivefx-contract[[]tp_wide[]]", "2 tests collected*"]
    )

    unknown = _pytest(project, "--drivefx-contract=tp_smal")  # the option overrides the ini value
    unknown.assert_outcomes(failed=1)
    unknown.stdout.fnmatch_lines(["unknown extractor 'tp_smal'. Did you mean: tp_small*"])


def test_the_example_plugins_own_suite_passes_from_its_own_folder():
    """The example plugin's tests, run as its author runs them: plain ``pytest`` in its folder.
    ``drivefx_contract = "auto"`` adds the contract test, and the fixture follows the example's
    own extractor only. (drivefx's suite does not collect that folder itself: from drivefx's
    root the fixture would follow drivefx's own 17 built-ins, a second contract run of them.)"""
    example = Path(__file__).resolve().parents[1] / "examples" / "drivefx-plugin-example"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    proc = subprocess.run([sys.executable, "-m", "pytest", *LOAD, "-p", "no:cacheprovider", "-v"],
                          cwd=example, env=env, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for line in ("drivefx-contract[example_tiny_cnn] PASSED",
                 "tests/test_example_plugin.py::test_registered_through_entry_point PASSED",
                 "tests/test_example_plugin.py::test_each_extractor_fits_a_small_features_dim[example_tiny_cnn] PASSED",
                 "tests/test_example_plugin.py::test_width_option_changes_the_network PASSED"):
        assert line in out, out
    assert "4 passed" in out and "nature_cnn" not in out, out
