"""drivefx's pytest plugin: the extractor contract as tests, in any project.

Installed with drivefx (a ``pytest11`` entry point) and inert unless asked:

``pytest --drivefx-contract``
    one test per extractor of the distributions under test (whose plugin code
    lives under pytest's rootdir, or that the rootdir's ``pyproject.toml``
    names), with ids like ``drivefx-contract[example_tiny_cnn]``;
``pytest --drivefx-contract='sam*,example_tiny_cnn'``
    the extractors matching any of these fnmatch patterns (``'*'``: all);
``drivefx_contract = auto`` (or patterns) in the ini file
    the same, for every run (an empty value, the default, is off).

A failing test shows the kit's one-line message naming the extractor and the
check; a plugin that failed to load is a failing test carrying its load error.
The ``drivefx_extractor_name`` fixture parametrises an author's own tests over
the same extractors (the distributions under test when the option is off).

Importing this module costs nothing: drivefx, torch and the registry load
only when a contract test or the fixture is actually wanted.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from drivefx_core.contract_targets import ContractTarget

OPTION = "--drivefx-contract"
INI = "drivefx_contract"
AUTO = "auto"
MARKER = "drivefx_contract"
FIXTURE = "drivefx_extractor_name"
_TARGETS = pytest.StashKey[dict]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("drivefx", "drivefx extractor contract")
    group.addoption(
        OPTION,
        dest="drivefx_contract",
        nargs="?",
        const=AUTO,
        default=None,
        metavar="PATTERN",
        help="collect one drivefx contract test per extractor: of the distributions under "
        "test (no value, or 'auto'), or matching comma-separated fnmatch PATTERNs ('*': all).",
    )
    parser.addini(
        INI,
        "drivefx contract tests for every run: 'auto' or comma-separated extractor patterns "
        "(empty: off; --drivefx-contract overrides it).",
        default="",
    )


@pytest.hookimpl(tryfirst=True)
def pytest_load_initial_conftests(early_config: pytest.Config, parser: pytest.Parser, args: list[str]) -> None:
    # argparse hands a bare `--drivefx-contract` the next word as its PATTERN, so
    # `pytest --drivefx-contract tests/` would lose its path: keep paths as paths.
    invocation = early_config.invocation_params.dir
    for i, arg in enumerate(args[:-1]):
        word = args[i + 1]
        if arg == OPTION and not word.startswith("-") and (invocation / word.split("::")[0]).exists():
            args[i] = f"{OPTION}={AUTO}"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", f"{MARKER}: a drivefx extractor contract test ({OPTION}).")


def _selection(config: pytest.Config) -> str | None:
    value = config.getoption("drivefx_contract")
    if value is None:
        value = str(config.getini(INI)).strip() or None
    return value


def _targets(config: pytest.Config, selection: str) -> list[ContractTarget]:
    """The targets of ``selection``, computed once per run; a selection error becomes a target."""
    cache = config.stash.setdefault(_TARGETS, {})
    if selection not in cache:
        cache[selection] = _resolve(config.rootpath, selection)
    return cache[selection]


def _resolve(rootpath: Path, selection: str) -> list[ContractTarget]:
    from drivefx_core.contract_targets import (
        ContractTarget,
        distributions_under_test,
        select_targets,
    )
    from drivefx_core.errors import DrivefxError

    try:
        if selection == AUTO:
            dists = distributions_under_test(rootpath)
            targets = select_targets(distributions=dists) if dists else []
            if not targets:
                why = (
                    f"no installed drivefx plugin has its code under {rootpath} or is named by its "
                    f"pyproject.toml; choose extractors with {OPTION}=PATTERN (e.g. '*')."
                )
                return [ContractTarget(AUTO, "", "", "", why)]
            return targets
        patterns = [p.strip() for p in selection.split(",") if p.strip()] or ["*"]
        return select_targets(patterns)
    except DrivefxError as exc:  # an unknown name: one failing test saying so, not a crash
        return [ContractTarget(selection, "", "", "", str(exc))]


class ContractFailure(Exception):
    """A contract test failed; the message is all the report shows."""


class ContractItem(pytest.Item):
    """The contract kit (:func:`drivefx_core.testing.run_contract`) on one extractor."""

    def __init__(self, *, target: ContractTarget, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.target = target
        self.add_marker(MARKER)

    def runtest(self) -> None:
        if self.target.load_error:
            raise ContractFailure(self.target.load_error)
        from drivefx_core.testing import run_contract

        results = run_contract(self.target.name)
        self.user_properties.append(("drivefx_checks", [r.to_dict() for r in results]))
        failed = [r for r in results if not r.passed]
        if failed:
            lines = [r.message + (f"\n  (raised at {r.raised_at})" if r.raised_at else "") for r in failed]
            raise ContractFailure("\n".join(lines))

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style=None):
        if isinstance(excinfo.value, ContractFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self):
        return self.path, None, self.name


class ContractCollector(pytest.Collector):
    """The contract tests of one run: ``drivefx-contract[<extractor>]`` each."""

    def __init__(self, *, targets: list[ContractTarget], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.targets = targets

    def collect(self) -> list[pytest.Item]:
        return [
            ContractItem.from_parent(self, name=f"{self.name}[{t.name}]", nodeid=f"{self.name}[{t.name}]", target=t)
            for t in self.targets
        ]


@pytest.hookimpl(tryfirst=True)  # before -k/-m deselection, so those apply to contract tests too
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    selection = _selection(config)
    if selection is None:
        return
    collector = ContractCollector.from_parent(
        session, name="drivefx-contract", nodeid="drivefx-contract", targets=_targets(config, selection)
    )
    # through the collection hooks, so reporters count and list these tests like any others
    config.hook.pytest_collectstart(collector=collector)
    report = collector.ihook.pytest_make_collect_report(collector=collector)
    collector.ihook.pytest_collectreport(report=report)
    items[:0] = [x for x in report.result if isinstance(x, pytest.Item)]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if FIXTURE not in metafunc.fixturenames:
        return
    selection = _selection(metafunc.config) or AUTO
    targets = _targets(metafunc.config, selection)
    errors = [t.load_error for t in targets if t.load_error]
    names = [t.name for t in targets if not t.load_error]
    if not names and errors:
        pytest.fail(f"{FIXTURE}: {errors[0]}", pytrace=False)
    metafunc.parametrize(FIXTURE, names, ids=names)


@pytest.fixture
def drivefx_extractor_name(request: pytest.FixtureRequest) -> str:
    """An extractor name: tests asking for it run once per selected extractor.

    The selection is ``--drivefx-contract``'s (or the ``drivefx_contract`` ini
    value's); without either, the extractors of the distributions under test.
    """
    return request.param
