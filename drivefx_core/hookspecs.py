"""The plugin hooks. A plugin module implements one or both with ``@hookimpl``.

Example, the whole of a plugin::

    from drivefx_core import ExtractorSpec, hookimpl

    @hookimpl
    def register_extractors(register):
        register(ExtractorSpec(name="tiny", family="mine", summary="...", factory=build_tiny))

Declare the module under the ``drivefx`` entry-point group of your package.
"""

from __future__ import annotations

from collections.abc import Callable

import pluggy

from drivefx_core.spec import ExtractorSpec

PROJECT = "drivefx"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def register_extractors(register: Callable[[ExtractorSpec], None]) -> None:
    """Register extractors by calling ``register(spec)`` once per backbone."""


@hookspec(firstresult=True)
def resolve_extractor(name: str) -> ExtractorSpec | None:
    """Return a spec for a name no plugin registered (e.g. ``timm/<model>``), or ``None``."""
