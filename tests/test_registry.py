"""The registry: entry points, broken plugins, duplicates, filters, suggestions."""

from __future__ import annotations

import subprocess
import sys

import pytest
from torch import nn

from drivefx_core import ExtractorSpec, Registry, hookimpl
from drivefx_core.errors import BrokenPluginError, DuplicateExtractorError, UnknownExtractorError
from tests.conftest import REPO, make_plugin_dist

BUILTINS = {
    "sam_msnet", "sam_msnet_nosam", "sam_msnet_3x3", "sam_msnet_7x7", "nature_cnn",
    "impala_cnn", "mobilenet_v3_small", "squeezenet1_1", "resnet18",
}

GOOD = """
from torch import nn
from drivefx_core import ExtractorSpec, hookimpl

@hookimpl
def register_extractors(register):
    register(ExtractorSpec(name="{name}", family="test", summary="s",
                           factory=lambda ctx: nn.Conv2d(ctx.in_channels, 4, 8, 8)))
"""


def _spec(name: str) -> ExtractorSpec:
    return ExtractorSpec(name=name, family="test", summary="s", factory=lambda ctx: nn.Identity())


def test_builtins_come_through_entry_points_and_core_imports_no_plugin():
    code = (
        "import sys, drivefx_core, drivefx_core.cli.main;"
        "assert not [m for m in sys.modules if m.startswith('drivefx_plugins')], 'core imported a plugin';"
        "from drivefx_core import get_registry; r = get_registry();"
        "print(' '.join(sorted({s.plugin for s in r.list()}))); print(' '.join(r.names()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    plugins, names = out.splitlines()
    assert BUILTINS <= set(names.split())
    assert "example_tiny_cnn" in names.split()
    assert {"sam_msnet", "classic", "torchvision", "timm", "example"} <= set(plugins.split())


def test_core_imports_no_plugin_even_lazily():
    """Every drivefx_core module imported (not only the start-up ones), plus the call that looks plugins up by path."""
    code = (
        "import importlib, pkgutil, sys, drivefx_core\n"
        "names = [m.name for m in pkgutil.walk_packages(drivefx_core.__path__, 'drivefx_core.')]\n"
        "for name in names: importlib.import_module(name)\n"
        "from drivefx_core.executors.ray_executor import RayExecutor\n"
        "shipped = RayExecutor(address='auto').job_runtime_env()['py_modules']\n"
        "print('COUNTS', len(names), len(shipped))\n"
        "print('PLUGINS', *sorted(m for m in sys.modules if m.split('.')[0] == 'drivefx_plugins'))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    lines = {ln.split()[0]: ln.split()[1:] for ln in proc.stdout.splitlines() if ln.strip()}
    n_modules, n_shipped = map(int, lines["COUNTS"])
    assert n_modules >= 40 and n_shipped == 2  # every module, and both packages shipped by path
    assert lines["PLUGINS"] == [], f"drivefx_core imported plugin modules: {lines['PLUGINS']}"


def test_core_source_has_no_plugin_import_anywhere():
    """Static check: no import of drivefx_plugins in any function body, no dynamic import by name."""
    import ast

    core = REPO / "drivefx_core"
    found = []
    for path in sorted(core.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            elif isinstance(node, ast.Call):
                fn = node.func
                called = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
                if called in ("import_module", "__import__"):
                    arg = node.args[0] if node.args else None
                    # a name computed at run time could be a plugin's: core imports only literals
                    names = [arg.value if isinstance(arg, ast.Constant) else "<dynamic>"]
            for name in names:
                if name.split(".")[0] == "drivefx_plugins" or name == "<dynamic>":
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}: {name}")
    assert not found, found


def test_builtin_specs_record_their_distribution():
    reg = Registry()
    spec = reg.get("resnet18")
    assert (spec.plugin, spec.distribution) == ("torchvision", "drivefx")
    assert spec.version


def test_in_process_plugin_registers_and_unregisters():
    reg = Registry(load_entry_points=False)

    class Plugin:
        @hookimpl
        def register_extractors(self, register):
            register(_spec("mine"))

    with reg.plugin(Plugin(), name="mine-plugin") as info:
        assert info.extractors == ["mine"]
        assert reg.get("mine").plugin == "mine-plugin"
    with pytest.raises(UnknownExtractorError):
        reg.get("mine")


def test_in_process_duplicate_names_both_plugins():
    reg = Registry(load_entry_points=False)

    class A:
        @hookimpl
        def register_extractors(self, register):
            register(_spec("same"))

    reg.register_plugin(A(), name="first")
    with pytest.raises(DuplicateExtractorError, match="'first'.*'second'"):
        reg.register_plugin(A(), name="second")
    assert reg.get("same").plugin == "first"  # nothing overwritten


def test_unknown_name_suggests_close_matches():
    reg = Registry()
    with pytest.raises(UnknownExtractorError, match="Did you mean: resnet18"):
        reg.get("resnet81")


def test_fnmatch_listing_is_naturally_sorted():
    reg = Registry()
    names = [s.name for s in reg.list("sam_msnet*")]
    assert names[0] == "sam_msnet" and set(names) == {n for n in BUILTINS if n.startswith("sam")}
    assert reg.list("nothing-matches-*") == []


def test_plugin_that_fails_to_import_is_broken_and_others_work(plugin_path):
    make_plugin_dist(plugin_path, "drivefx-broken", "drivefx_broken", "import not_a_module_xyz\n")
    reg = Registry()
    broken = {p.name: p for p in reg.plugins()}["drivefx_broken"]
    assert broken.broken and "not_a_module_xyz" in broken.error
    assert broken.distribution == "drivefx-broken"
    assert reg.get("nature_cnn").name == "nature_cnn"  # everything else keeps working
    with pytest.raises(UnknownExtractorError, match="drivefx_broken.*not_a_module_xyz"):
        reg.get("whatever_it_provides")


def test_plugin_whose_hook_raises_names_plugin_and_original_error(plugin_path):
    make_plugin_dist(
        plugin_path, "drivefx-raises", "drivefx_raises",
        """
        from torch import nn
        from drivefx_core import ExtractorSpec, hookimpl

        @hookimpl
        def register_extractors(register):
            register(ExtractorSpec(name="half_done", family="t", summary="s", factory=nn.Identity))
            raise RuntimeError("weights index unreachable")
        """,
    )
    reg = Registry()
    with pytest.raises(BrokenPluginError, match="drivefx_raises.*RuntimeError: weights index unreachable"):
        reg.get("half_done")
    assert "nature_cnn" in reg.names()


def test_two_plugins_registering_one_name_is_a_conflict_naming_both(plugin_path):
    make_plugin_dist(plugin_path, "drivefx-dup-a", "dup_a", GOOD.format(name="twin"))
    make_plugin_dist(plugin_path, "drivefx-dup-b", "dup_b", GOOD.format(name="twin"))
    reg = Registry()
    with pytest.raises(DuplicateExtractorError, match="'dup_a' and 'dup_b'"):
        reg.get("twin")
    assert reg.conflicts() == {"twin": ["dup_a", "dup_b"]}
    assert "twin" not in reg.names()


def test_env_var_limits_which_distributions_load(plugin_path, monkeypatch):
    make_plugin_dist(plugin_path, "drivefx-extra", "extra_plugin", GOOD.format(name="extra_one"))
    monkeypatch.setenv("DRIVEFX_PLUGINS", "drivefx-extra")
    reg = Registry()
    assert reg.names() == ["extra_one"]
    monkeypatch.setenv("DRIVEFX_PLUGINS", "drivefx")
    assert "extra_one" not in Registry().names() and "resnet18" in Registry().names()
    monkeypatch.setenv("DRIVEFX_PLUGINS", "")
    assert Registry().names() == []


def test_resolver_hook_answers_unregistered_names():
    reg = Registry(load_entry_points=False)

    class Resolver:
        @hookimpl
        def resolve_extractor(self, name):
            return _spec(name) if name.startswith("dyn/") else None

    reg.register_plugin(Resolver(), name="resolver")
    assert reg.get("dyn/anything").name == "dyn/anything"
    with pytest.raises(UnknownExtractorError):
        reg.get("static")


def test_spec_rejects_bad_names():
    with pytest.raises(ValueError, match="not valid"):
        _spec("Has Spaces")


def test_resolved_specs_record_their_plugin_and_are_cached():
    reg = Registry()
    spec = reg.get("timm/resnet14t")
    assert (spec.plugin, spec.distribution) == ("timm", "drivefx")
    assert reg.get("timm/resnet14t") is spec


MISSPELT = """
from torch import nn
from drivefx_core import ExtractorSpec, hookimpl

@hookimpl
def register_extractor(register):
    register(ExtractorSpec(name="never_seen", family="t", summary="s", factory=nn.Identity))
"""


def test_misspelt_hook_is_a_broken_plugin_naming_the_right_hook(plugin_path):
    make_plugin_dist(plugin_path, "drivefx-misspelt", "drivefx_misspelt", MISSPELT)
    make_plugin_dist(plugin_path, "drivefx-fine", "fine_plugin", GOOD.format(name="fine_one"))
    reg = Registry()
    info = {p.name: p for p in reg.plugins()}["drivefx_misspelt"]
    assert info.broken and info.distribution == "drivefx-misspelt"
    assert "'register_extractor'" in info.error and "'register_extractors'" in info.error
    assert {"fine_one", "nature_cnn"} <= set(reg.names())  # the others still load
    assert reg.pm.get_plugin("drivefx_misspelt") is None  # isolated: nothing of it stays registered
    reg.pm.check_pending()
    with pytest.raises(UnknownExtractorError, match="drivefx_misspelt.*register_extractors"):
        reg.get("never_seen")


def test_misspelt_hook_in_process_raises_at_once():
    reg = Registry(load_entry_points=False)

    class Typo:
        @hookimpl
        def resolve_extractors(self, name):
            return None

    with pytest.raises(BrokenPluginError, match="'resolve_extractors'.*'resolve_extractor'"):
        reg.register_plugin(Typo(), name="typo")
    assert reg.plugins() == [] and reg.pm.get_plugin("typo") is None


def test_hook_with_arguments_its_spec_lacks_is_broken_not_fatal(plugin_path):
    make_plugin_dist(plugin_path, "drivefx-badargs", "drivefx_badargs", MISSPELT.replace(
        "register_extractor(register)", "register_extractors(register, extra)"))
    reg = Registry()
    info = {p.name: p for p in reg.plugins()}["drivefx_badargs"]
    assert info.broken and "extra" in info.error
    assert "nature_cnn" in reg.names()


def test_resolve_extractor_is_called_through_pluggy_first_result_wins():
    reg = Registry(load_entry_points=False)
    calls = []

    class Late:
        @hookimpl(trylast=True)
        def resolve_extractor(self, name):
            calls.append("late")
            return _spec(name)

    class Early:
        @hookimpl
        def resolve_extractor(self, name):
            calls.append("early")
            return _spec(name) if name == "dyn/x" else None

    reg.register_plugin(Early(), name="early")
    reg.register_plugin(Late(), name="late")  # registered last, but trylast: pluggy asks it last
    assert reg.get("dyn/x").plugin == "early" and calls == ["early"]
    assert reg.get("dyn/y").name == "dyn/y" and calls == ["early", "early", "late"]
