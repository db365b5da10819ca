"""Which extractors a contract run covers: by name pattern, or by the distributions under test.

``drivefx check`` and the pytest plugin (:mod:`drivefx_pytest`) both pick their
extractors here, so the two agree. A target that cannot run (its plugin failed
to load, its hook raised, or two plugins registered its name) carries the
registry's one-line message as ``load_error``: it is reported as a failure,
never skipped and never a crash.
"""

from __future__ import annotations

import fnmatch
import importlib.metadata as md
import importlib.util
import re
import site
import sys
import sysconfig
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivefx_core.errors import DrivefxError, UnknownExtractorError
from drivefx_core.registry import ENTRY_POINT_GROUP, Registry, get_registry

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

GLOB_CHARS = "*?["


@dataclass(frozen=True)
class ContractTarget:
    """One extractor to run the contract on, or a plugin that failed before registering any."""

    #: the extractor name, or ``<plugin>:*`` for a plugin that failed to import
    name: str
    plugin: str
    distribution: str
    version: str
    #: why it cannot run (one line, names the plugin and the fix); ``None`` when it can
    load_error: str | None = None


def normalise_distribution(name: str) -> str:
    """PEP 503 form of a distribution name: ``Drivefx_Plugin.X`` -> ``drivefx-plugin-x``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _is_glob(pattern: str) -> bool:
    return any(c in pattern for c in GLOB_CHARS)


def _installed_roots() -> list[Path]:
    # site-packages may sit under a project folder (project/.venv): code found
    # there is installed, not under test
    paths = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    paths.update(site.getsitepackages() if hasattr(site, "getsitepackages") else [])
    paths.add(site.getusersitepackages())
    return [Path(p).resolve() for p in paths if p]


def _is_under(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def _code_locations(module: str) -> list[Path]:
    """Where a top-level module or package lives, without importing it."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return []
    if spec is None:
        return []
    if spec.submodule_search_locations:
        return [Path(p).resolve() for p in spec.submodule_search_locations]
    return [Path(spec.origin).resolve()] if spec.origin and spec.origin != "built-in" else []


def _pyproject_name(root: Path) -> str | None:
    path = root / "pyproject.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return None
    name = data.get("project", {}).get("name")
    return normalise_distribution(name) if isinstance(name, str) else None


def distributions_under_test(root: str | Path) -> set[str]:
    """Distributions (normalised names) with a ``drivefx`` plugin whose code is under ``root``.

    A plugin counts when its entry point's top-level package lives under
    ``root`` (a checkout, or an editable install of one) but not inside an
    installed ``site-packages`` there, or when ``root/pyproject.toml`` names
    its distribution (a checkout whose package was installed normally).
    """
    root = Path(root).resolve()
    installed = [p for p in _installed_roots() if _is_under(p, root)]
    found: set[str] = set()
    named = _pyproject_name(root)
    for ep in md.entry_points(group=ENTRY_POINT_GROUP):
        if ep.dist is None:
            continue
        dist = normalise_distribution(ep.dist.name)
        if dist == named:
            found.add(dist)
            continue
        for loc in _code_locations(ep.module.split(".")[0]):
            if _is_under(loc, root) and not any(_is_under(loc, p) for p in installed):
                found.add(dist)
    return found


def _load_error(registry: Registry, name: str) -> str | None:
    try:
        registry.get(name)
    except DrivefxError as exc:
        return str(exc)
    return None


def select_targets(
    patterns: Sequence[str] = ("*",),
    *,
    distributions: Iterable[str] | None = None,
    registry: Registry | None = None,
) -> list[ContractTarget]:
    """The targets matching any fnmatch ``pattern``, naturally sorted, broken ones last.

    With ``distributions``, only plugins of those distributions count (the
    pytest plugin's default). Without, a pattern that matches nothing raises
    :class:`~drivefx_core.errors.UnknownExtractorError`, and a literal name is
    looked up (so names resolved on demand, like ``timm/<model>``, work and
    unknown ones get the registry's suggestions).
    """
    reg = registry or get_registry()
    dists = None if distributions is None else {normalise_distribution(d) for d in distributions}
    plugins = {p.name: p for p in reg.plugins()}

    def wanted_plugin(plugin: str) -> bool:
        info = plugins.get(plugin)
        return dists is None or (info is not None and normalise_distribution(info.distribution) in dists)

    def matches(name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, p) for p in patterns)

    targets: dict[str, ContractTarget] = {}
    for spec in reg.list():
        if matches(spec.name) and wanted_plugin(spec.plugin):
            targets[spec.name] = ContractTarget(spec.name, spec.plugin, spec.distribution, spec.version)
    problems: list[ContractTarget] = []
    for name, plugin in sorted(reg.broken_extractors().items()):
        if matches(name) and wanted_plugin(plugin):
            info = plugins[plugin]
            problems.append(
                ContractTarget(name, plugin, info.distribution, info.version, _load_error(reg, name))
            )
    for name, owners in sorted(reg.conflicts().items()):
        if matches(name) and any(wanted_plugin(p) for p in owners):
            problems.append(ContractTarget(name, ", ".join(owners), "", "", _load_error(reg, name)))
    for info in plugins.values():
        label = f"{info.name}:*"
        if info.broken and not info.extractors and matches(label) and wanted_plugin(info.name):
            why = (
                f"plugin {info.name!r} ({info.distribution} {info.version}) is broken: {info.error}. "
                "Fix or reinstall that plugin."
            )
            problems.append(ContractTarget(label, info.name, info.distribution, info.version, why))

    if dists is None:
        seen = set(targets) | {t.name for t in problems}
        for pattern in patterns:
            if any(fnmatch.fnmatchcase(n, pattern) for n in seen):
                continue
            if _is_glob(pattern):
                raise UnknownExtractorError(
                    f"no extractor matches {pattern!r}. Run `drivefx list-extractors` to see them all."
                )
            spec = reg.get(pattern)  # resolved on demand, or the registry's one-line error
            targets[spec.name] = ContractTarget(spec.name, spec.plugin, spec.distribution, spec.version)
    ordered = [targets[n] for n in sorted(targets, key=_natural_key)]
    return ordered + problems


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]
