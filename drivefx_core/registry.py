"""The extractor registry: one pluggy ``PluginManager`` and the specs it collected.

Plugins are found through the ``drivefx`` entry-point group (the built-ins in
``drivefx_plugins`` too). Loading is fault-isolated: a plugin that fails to
import, or whose hook raises, is recorded as broken with its error and every
other extractor keeps working. So is a plugin whose hook has no spec (a
misspelt ``register_extractor``): pluggy's ``check_pending`` runs after each
plugin registers, and the error names the hook it meant. Two plugins registering one name is a conflict
that names both; nothing is silently overwritten or renamed.

``DRIVEFX_PLUGINS`` limits which plugins load: a comma-separated list of
distribution names (``drivefx`` for the built-ins) or entry-point names. Unset
loads everything; set to an empty string loads none.
"""

from __future__ import annotations

import difflib
import fnmatch
import importlib.metadata as md
import os
import re
import threading
import types
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import pluggy

import drivefx_core.hookspecs as hookspecs
from drivefx_core.errors import (
    BrokenPluginError,
    DuplicateExtractorError,
    UnknownExtractorError,
    did_you_mean,
)
from drivefx_core.spec import ExtractorSpec

ENTRY_POINT_GROUP = "drivefx"
PLUGINS_ENV_VAR = "DRIVEFX_PLUGINS"
IN_PROCESS = "<in-process>"


@dataclass
class PluginInfo:
    """One loaded (or failed) plugin."""

    name: str
    distribution: str
    version: str
    hooks: list[str] = field(default_factory=list)
    extractors: list[str] = field(default_factory=list)
    error: str | None = None

    @property
    def broken(self) -> bool:
        return self.error is not None


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _unknown_hook_text(hook: str) -> str:
    known = [n for n in dir(hookspecs) if getattr(getattr(hookspecs, n), "drivefx_spec", None)]
    close = difflib.get_close_matches(hook, known, n=1, cutoff=0.6)
    fix = f"rename it to {close[0]!r}" if close else f"the hooks are {', '.join(sorted(known))}"
    return f"unknown hook {hook!r} (no drivefx hook has that name); {fix}"


def _natural_key(name: str) -> list:
    # timm-style natural sort: resnet18 before resnet101
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


class Registry:
    """Extractor specs by name, collected from plugins.

    Use :func:`get_registry` for the process-wide instance; build a private one
    with ``Registry(load_entry_points=False)`` in tests.
    """

    def __init__(self, load_entry_points: bool = True) -> None:
        self.pm = pluggy.PluginManager(hookspecs.PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self._specs: dict[str, ExtractorSpec] = {}
        self._conflicts: dict[str, list[str]] = {}
        self._broken_names: dict[str, str] = {}  # extractor -> plugin whose hook raised
        self._plugins: dict[str, PluginInfo] = {}
        self._resolved: dict[str, ExtractorSpec] = {}  # answers of resolve_extractor hooks
        self._lock = threading.RLock()
        if load_entry_points:
            self._load_entry_points()

    # -- loading ---------------------------------------------------------
    def _wanted(self, ep: md.EntryPoint) -> bool:
        allowed = os.environ.get(PLUGINS_ENV_VAR)
        if allowed is None:
            return True
        names = {n.strip() for n in allowed.split(",") if n.strip()}
        dist = ep.dist.name if ep.dist else ""
        return ep.name in names or dist in names

    def _load_entry_points(self) -> None:
        seen: set[str] = set()
        eps = list(md.entry_points(group=ENTRY_POINT_GROUP))
        allowed = os.environ.get(PLUGINS_ENV_VAR)
        if allowed is not None:
            # a misspelt name would silently hide every extractor: show it as a broken plugin
            known = {ep.name for ep in eps} | {ep.dist.name for ep in eps if ep.dist}
            for n in sorted({n.strip() for n in allowed.split(",") if n.strip()} - known):
                self._plugins[n] = PluginInfo(
                    n, "?", "?",
                    error=f"{PLUGINS_ENV_VAR} names {n!r}, but no installed plugin is called that."
                          f"{did_you_mean(n, sorted(known))} Installed: {', '.join(sorted(known))}.",
                )
        for ep in eps:
            if ep.name in seen or not self._wanted(ep):
                continue  # the same dist can appear twice on sys.path
            seen.add(ep.name)
            dist = ep.dist.name if ep.dist else "?"
            version = ep.dist.version if ep.dist else "?"
            try:
                module = ep.load()
            except Exception as exc:  # any import failure must not take others down
                self._plugins[ep.name] = PluginInfo(
                    ep.name, dist, version, error=f"import failed: {_error_text(exc)}"
                )
                continue
            self._register_plugin(module, ep.name, dist, version, strict=False)

    def _unknown_hooks(self, plugin: object) -> list[str]:
        """Hooks ``plugin`` implements that no spec declares (pluggy's ``check_pending``, per plugin)."""
        try:
            self.pm.check_pending()
        except pluggy.PluginValidationError as exc:
            if exc.plugin is not plugin:  # an earlier plugin is never left unvalidated
                raise
        else:
            return []
        return sorted(
            h.name for h in self.pm.get_hookcallers(plugin) or []
            if not h.has_spec() and not h.name.startswith("_")
        )

    def _register_plugin(
        self, plugin: object, name: str, dist: str, version: str, *, strict: bool
    ) -> PluginInfo:
        info = PluginInfo(name, dist, version)
        try:
            self.pm.register(plugin, name=name)
        except pluggy.PluginValidationError as exc:  # a hook with arguments its spec lacks
            if strict:
                raise BrokenPluginError(f"plugin {name!r}: {exc}") from exc
            info.error = str(exc)
            self._plugins[name] = info
            return info
        unknown = self._unknown_hooks(plugin)
        if unknown:
            # a misspelt hook registers nothing and would otherwise say nothing
            info.hooks = unknown
            info.error = "; ".join(_unknown_hook_text(h) for h in unknown)
            self.pm.unregister(plugin)
            if strict:
                raise BrokenPluginError(f"plugin {name!r}: {info.error}")
            self._plugins[name] = info
            return info
        info.hooks = sorted(
            h.name for h in self.pm.get_hookcallers(plugin) or [] if not h.name.startswith("_")
        )
        self._plugins[name] = info
        impls = [
            i for i in self.pm.hook.register_extractors.get_hookimpls() if i.plugin is plugin
        ]
        added: list[ExtractorSpec] = []

        def register(spec: ExtractorSpec) -> None:
            if not isinstance(spec, ExtractorSpec):
                raise TypeError(f"register() takes an ExtractorSpec, got {type(spec).__name__}")
            added.append(spec.with_origin(name, dist, version))

        try:
            for impl in impls:
                impl.function(register=register)
        except Exception as exc:
            info.error = f"register_extractors raised {_error_text(exc)}"
            info.extractors = [s.name for s in added]
            for spec in added:
                self._broken_names[spec.name] = name
            if strict:
                self.pm.unregister(plugin)
                del self._plugins[name]
                raise
            return info

        if strict:  # in-process: fail loudly and leave nothing half-registered
            for spec in added:
                if spec.name in self._specs or spec.name in self._conflicts:
                    other = self._origin_of(spec.name)
                    self.pm.unregister(plugin)
                    del self._plugins[name]
                    raise DuplicateExtractorError(
                        f"extractor {spec.name!r} is registered by both plugin {other!r} and "
                        f"plugin {name!r}; rename one of them."
                    )
        for spec in added:
            self._add(spec)
        info.extractors = [s.name for s in added]
        return info

    def _origin_of(self, name: str) -> str:
        if name in self._specs:
            return self._specs[name].plugin
        return ", ".join(self._conflicts.get(name, []))

    def _add(self, spec: ExtractorSpec) -> None:
        if spec.name in self._conflicts:
            self._conflicts[spec.name].append(spec.plugin)
        elif spec.name in self._specs:
            first = self._specs.pop(spec.name)
            self._conflicts[spec.name] = [first.plugin, spec.plugin]
        else:
            self._specs[spec.name] = spec

    # -- in-process registration (tests, notebooks) ----------------------
    def register_plugin(self, plugin: object, name: str | None = None) -> PluginInfo:
        """Register a plugin object (module or class instance) in this process.

        Raises :class:`DuplicateExtractorError` at once if one of its names is
        taken, and re-raises an exception from its hook.
        """
        name = name or getattr(plugin, "__name__", None) or type(plugin).__name__
        with self._lock:
            return self._register_plugin(plugin, name, IN_PROCESS, "", strict=True)

    def unregister_plugin(self, name: str) -> None:
        """Remove a plugin registered in-process and its extractors."""
        with self._lock:
            info = self._plugins.pop(name, None)
            plugin = self.pm.get_plugin(name)
            if plugin is not None:
                self.pm.unregister(plugin)
            self._resolved = {k: v for k, v in self._resolved.items() if v.plugin != name}
            if info is None:
                return
            for ext in info.extractors:
                spec = self._specs.get(ext)
                if spec is not None and spec.plugin == name:
                    del self._specs[ext]
                if self._broken_names.get(ext) == name:
                    del self._broken_names[ext]

    @contextmanager
    def plugin(self, plugin: object, name: str | None = None) -> Iterator[PluginInfo]:
        """``with registry.plugin(obj):`` registers ``obj`` for the block only."""
        info = self.register_plugin(plugin, name)
        try:
            yield info
        finally:
            self.unregister_plugin(info.name)

    # -- lookup ------------------------------------------------------------
    def names(self) -> list[str]:
        """Every usable extractor name, naturally sorted."""
        return sorted(self._specs, key=_natural_key)

    def get(self, name: str) -> ExtractorSpec:
        """The spec called ``name``; raises a one-line, actionable error otherwise."""
        if isinstance(name, ExtractorSpec):
            return name
        spec = self._specs.get(name)
        if spec is not None:
            return spec
        if name in self._conflicts:
            plugins = " and ".join(repr(p) for p in self._conflicts[name])
            raise DuplicateExtractorError(
                f"extractor {name!r} is registered by plugins {plugins}; uninstall one, or "
                f"limit loading with {PLUGINS_ENV_VAR}=<distribution,...>."
            )
        if name in self._broken_names:
            plugin = self._plugins[self._broken_names[name]]
            raise BrokenPluginError(
                f"extractor {name!r} comes from plugin {plugin.name!r} "
                f"({plugin.distribution} {plugin.version}), which is broken: {plugin.error}. "
                "Fix or reinstall that plugin."
            )
        resolved = self._resolve(name)
        if resolved is not None:
            return resolved
        hint = did_you_mean(name, self.names())
        broken = [p for p in self._plugins.values() if p.broken]
        if broken:
            hint += " Broken plugins that may provide it: " + "; ".join(
                f"{p.name} ({p.error})" for p in broken
            ) + "."
        raise UnknownExtractorError(
            f"unknown extractor {name!r}.{hint} Run `drivefx list-extractors` to see them all."
        )

    def _resolve(self, name: str) -> ExtractorSpec | None:
        """Ask the ``resolve_extractor`` hooks through pluggy (``firstresult``: the first answer wins); cache it."""
        with self._lock:
            if name in self._resolved:
                return self._resolved[name]
            spec = self.pm.hook.resolve_extractor(name=name)
            if spec is None:
                return None
            info = self._plugin_defining(spec)
            if info is not None and not spec.plugin:
                spec = spec.with_origin(info.name, info.distribution, info.version)
            self._resolved[name] = spec
            return spec

    def _plugin_defining(self, spec: ExtractorSpec) -> PluginInfo | None:
        """The resolver plugin whose module defines ``spec``'s factory.

        pluggy returns the answer, not who gave it. Entry-point plugins are
        modules of their own, so the module is exact for them; in-process
        plugins sharing a module go to the first one in pluggy's call order.
        """
        factory = getattr(spec.factory, "func", spec.factory)  # functools.partial
        where = getattr(factory, "__module__", None) or type(factory).__module__
        for impl in reversed(self.pm.hook.resolve_extractor.get_hookimpls()):  # pluggy's call order
            plugin = impl.plugin
            module = plugin.__name__ if isinstance(plugin, types.ModuleType) else type(plugin).__module__
            if where == module or where.startswith(module + "."):
                return self._plugins.get(impl.plugin_name)
        return None

    def list(self, pattern: str = "*") -> list[ExtractorSpec]:
        """Usable specs whose name matches the fnmatch ``pattern``, naturally sorted."""
        return [self._specs[n] for n in self.names() if fnmatch.fnmatchcase(n, pattern)]

    def conflicts(self) -> dict[str, list[str]]:
        """Names registered by more than one plugin, with those plugins."""
        return {k: list(v) for k, v in self._conflicts.items()}

    def broken_extractors(self) -> dict[str, str]:
        """Names registered by a plugin whose hook then raised, with that plugin."""
        return dict(self._broken_names)

    def plugins(self) -> list[PluginInfo]:
        """Every plugin seen, broken ones included."""
        return sorted(self._plugins.values(), key=lambda p: p.name)


_registry: Registry | None = None
_registry_lock = threading.Lock()


def get_registry() -> Registry:
    """The process-wide registry, loading entry points on first use."""
    global _registry
    with _registry_lock:
        if _registry is None:
            _registry = Registry()
        return _registry


def reset_registry() -> None:
    """Forget the process-wide registry (it reloads on next use), e.g. after installing a plugin."""
    global _registry
    with _registry_lock:
        _registry = None


def get_spec(name: str) -> ExtractorSpec:
    """Shortcut for ``get_registry().get(name)``."""
    return get_registry().get(name)

