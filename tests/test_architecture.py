"""drivefx_core's modules import in one direction only (docs/architecture.md).

Every import of a drivefx_core module counts, module-level and inside
functions alike (``from . import x`` resolved): a function-level import can
hide a cycle, never excuse one. :data:`LAYERS` is the one declaration of the
layer order; a module may import modules of its own layer or below, and the
graph has no cycle at all.
"""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "drivefx_core"

#: Lowest first. A module belongs to the first layer with a pattern that matches its name.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("drivefx_core.errors", "drivefx_core.version", "drivefx_core.interrupt",
              "drivefx_core.introspect", "drivefx_core.numbers", "drivefx_core.memory",
              "drivefx_core.allocator")),
    ("spec", ("drivefx_core.spec", "drivefx_core.hookspecs")),
    ("registry", ("drivefx_core.registry",)),
    ("options", ("drivefx_core.options",)),
    ("scenarios", ("drivefx_core.scenarios", "drivefx_core.scenarios.*")),
    ("model", ("drivefx_core.model", "drivefx_core.model.*")),
    ("runtime", ("drivefx_core.runtime", "drivefx_core.runtime.*", "drivefx_core.speed",
                 "drivefx_core.optim")),
    ("sb3", ("drivefx_core.extractor", "drivefx_core.progress", "drivefx_core.castcache")),
    # the contract kit, and what it measures on a network: the signal check and learning diagnostics
    ("api", ("drivefx_core", "drivefx_core.testing", "drivefx_core.contract_targets",
             "drivefx_core.signalcheck", "drivefx_core.diagnostics")),
    ("io", ("drivefx_core.config", "drivefx_core.config_sources", "drivefx_core.config_values",
            "drivefx_core.provenance", "drivefx_core.studylock")),
    # the trial folder (names, checks, TrialFolder) sits with the evaluation: its checks read
    # evaluation records, and the untrained baseline writes through it
    ("evaluation", ("drivefx_core.evaluation", "drivefx_core.trialfolder", "drivefx_core.trialfolder.*",
                    "drivefx_core.baselines")),
    ("trial", ("drivefx_core.trial", "drivefx_core.trial.*")),
    ("executors", ("drivefx_core.executors", "drivefx_core.executors.*")),
    # reading study folders and their statistics: the study's summary uses them, the report more;
    # and the figure helpers (Agg backend, DPI, save) that the report and the robustness images share
    ("results", ("drivefx_core.report.data", "drivefx_core.report.stats", "drivefx_core.report.figures")),
    ("study", ("drivefx_core.study", "drivefx_core.study.*")),
    # the analysis side, one layer per part: each reads what the ones below it wrote
    ("measure", ("drivefx_core.measure", "drivefx_core.measure.*")),
    ("robustness", ("drivefx_core.robustness", "drivefx_core.robustness.*")),
    ("report", ("drivefx_core.report", "drivefx_core.report.*")),
    ("export", ("drivefx_core.export",)),
    ("cli", ("drivefx_core.cli", "drivefx_core.cli.*")),
)


def modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (file, is_package)}`` for every module of drivefx_core."""
    out = {}
    for path in sorted((root / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def import_graph(root: Path = ROOT) -> dict[str, dict[str, int]]:
    """``{module: {imported drivefx_core module: line}}``, every import in the file."""
    mods = modules(root)

    def owner(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, dict[str, int]] = {}
    for name, (path, is_pkg) in mods.items():
        here = name if is_pkg else name.rpartition(".")[0]
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                # `from pkg import sub` runs pkg (its __init__) and imports the submodule
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in mods]
            for t in targets:
                if t.split(".")[0] != PACKAGE:
                    continue
                target = owner(t)
                if target and target != name:
                    edges.setdefault(target, node.lineno)
        graph[name] = edges
    return graph


def layer_of(module: str) -> int:
    for i, (_, patterns) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(module, p) for p in patterns):
            return i
    raise LookupError(module)


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_every_module_has_a_layer(graph):
    missing = []
    for m in graph:
        try:
            layer_of(m)
        except LookupError:
            missing.append(m)
    assert not missing, f"add these modules to LAYERS in {__file__}: {missing}"


def test_no_import_cycle(graph):
    assert cycles(graph) == []


def test_layers_import_downward_only(graph):
    names = [n for n, _ in LAYERS]
    upward = [
        f"{m} ({names[layer_of(m)]}) imports {t} ({names[layer_of(t)]}) at line {line}"
        for m, edges in sorted(graph.items())
        for t, line in sorted(edges.items())
        if layer_of(t) > layer_of(m)
    ]
    assert upward == []


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from drivefx_core import b\n")
    (pkg / "b.py").write_text("from . import a\n")
    (pkg / "sub" / "__init__.py").write_text("from .c import X\n")
    (pkg / "sub" / "c.py").write_text("from .. import a\nX = 1\n")
    (pkg / "d.py").write_text("import drivefx_core.sub.c as c\nfrom drivefx_core.sub.c import X\n")
    g = import_graph(tmp_path)
    assert g["drivefx_core.a"] == {"drivefx_core": 2, "drivefx_core.b": 2}
    assert g["drivefx_core.b"] == {"drivefx_core": 1, "drivefx_core.a": 1}
    assert g["drivefx_core.sub"] == {"drivefx_core.sub.c": 1}
    assert g["drivefx_core.sub.c"] == {"drivefx_core": 1, "drivefx_core.a": 1}
    assert g["drivefx_core.d"] == {"drivefx_core.sub.c": 1}
    assert cycles(g) == [["drivefx_core.a", "drivefx_core.b"]]
