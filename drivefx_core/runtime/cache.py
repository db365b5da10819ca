"""drivefx's cache folder, ``$DRIVEFX_CACHE_DIR``: where it is, and reading and merging a
cache file's entries atomically. Its files: ``speed.json``, the one calibration cache (what
an entry's key holds is the decision's business, :func:`drivefx_core.runtime.decide.cache_key`),
and ``params.json``, parameter counts of registered extractors
(:func:`drivefx_core.cli.extractors.paper_parameters`).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

CACHE_ENV_VAR = "DRIVEFX_CACHE_DIR"
CACHE_FILE = "speed.json"
CACHE_FORMAT = 1


# -- the cache ------------------------------------------------------------------------


def cache_dir() -> Path:
    """``$DRIVEFX_CACHE_DIR``, else ``$XDG_CACHE_HOME/drivefx``, else ``~/.cache/drivefx``."""
    env = os.environ.get(CACHE_ENV_VAR)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "drivefx"


def cache_path() -> Path:
    return cache_dir() / CACHE_FILE


def read_cache(path: Path) -> dict[str, Any]:
    """The entries of the cache file ``path`` ({} when it is missing, unreadable or another format)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT:
        return {}
    entries = data.get("entries")
    return entries if isinstance(entries, dict) else {}


def write_cache_entry(path: Path, key: str, entry: Mapping[str, Any]) -> None:
    """Merge one entry into the cache file ``path``, atomically (temp file + ``os.replace``);
    silently nothing where it cannot be written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        entries = read_cache(path)
        entries[key] = dict(entry)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".json")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"format": CACHE_FORMAT, "entries": entries}, f, indent=1, sort_keys=True)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home must not stop training: the decision is just not cached


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return repr(value)


