"""Config data from where it is written, as nested dicts: ``--set`` text, TOML/YAML files,
Python overrides, merged in order.

Nothing here knows the schema: :mod:`drivefx_core.config` checks the merged dicts
(``Config.from_dict``). What is refused here is what cannot be config data at all: a
file that is missing, unreadable, not UTF-8, not valid TOML/YAML or not a table; a
``--set`` item without ``=`` or a dotted key; YAML whose aliases expand past
:data:`MAX_CONFIG_VALUES`.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from drivefx_core.errors import ConfigError, first_line

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, as a package
    import tomli as tomllib  # type: ignore[no-redef]


def parse_value(text: str) -> Any:
    """A ``--set`` value: a TOML literal (``1e-4``, ``true``, ``[64, 64]``, ``"x"``), else YAML
    (``null``, ``{a: 1}``, bare words), else the text itself."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    check_expanded_size(value, f"--set value {text[:40]!r}")
    return value


#: values a config may hold once YAML aliases are expanded; drivefx's own configs hold
#: under 200, and a 2 KB file of nested anchors expands to millions (an "alias bomb")
MAX_CONFIG_VALUES = 100_000


def check_expanded_size(data: Any, source: str) -> None:
    """Refuse data that YAML aliases make huge or circular, before anything copies it.

    ``yaml.safe_load`` keeps an alias as a shared object, so parsing is quick; it is
    ``deepcopy``, JSON and fingerprints that expand it. Sizes are counted once per
    shared object (memoised by ``id``), so the check itself stays quick.
    """
    sizes: dict[int, int] = {}
    open_: set[int] = set()

    def size(obj: Any) -> int:
        if not isinstance(obj, dict | list):
            return 1
        key = id(obj)
        if key in sizes:
            return sizes[key]
        if key in open_:
            raise ConfigError(f"{source} refers to itself (a YAML alias inside its own anchor); "
                              "write the values out instead.")
        open_.add(key)
        items = obj.values() if isinstance(obj, dict) else obj
        total = 1
        for item in items:
            total += size(item)
            if total > MAX_CONFIG_VALUES:
                raise ConfigError(
                    f"{source} expands to over {MAX_CONFIG_VALUES:,} values (YAML anchors and "
                    "aliases nested in each other); a config needs a few hundred: write the values "
                    "out, with fewer aliases.")
        open_.discard(key)
        sizes[key] = total
        return total

    size(data)


def _split_key(key: str) -> list[str]:
    parts = key.strip().split(".")
    if not key.strip() or any(not p for p in parts):
        raise ConfigError(f"--set key {key!r} is not a dotted key; write e.g. ppo.learning_rate=1e-4.")
    if parts[0] == "extractors":
        # extractors.<name>.<option>: extractor names may contain dots (timm/...)
        if len(parts) < 3:
            raise ConfigError(
                f"--set key {key!r} needs an extractor and an option: extractors.<name>.<option>=VALUE."
            )
        return ["extractors", ".".join(parts[1:-1]), parts[-1]]
    return parts


def parse_sets(items: Sequence[str]) -> dict[str, Any]:
    """``["ppo.n_steps=256", "env.config.duration=20"]`` -> a nested dict."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(
                f"--set {item!r} has no '='; write KEY=VALUE, e.g. --set ppo.learning_rate=1e-4."
            )
        key, _, raw = item.partition("=")
        set_dotted(out, _split_key(key), parse_value(raw))
    return out


def set_dotted(d: dict[str, Any], parts: Sequence[str], value: Any) -> None:
    """``d[parts[0]][parts[1]]... = value``, making the tables on the way (a non-table is replaced)."""
    cur = d
    for p in parts[:-1]:
        nxt = cur.get(p)
        if not isinstance(nxt, dict):
            nxt = cur[p] = {}
        cur = nxt
    cur[parts[-1]] = value


def deep_merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``update`` over ``base``; nested mappings merge, everything else replaces."""
    out = copy.deepcopy(dict(base))
    for k, v in update.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def normalise_overrides(overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """Python overrides as nested dicts; dotted keys (``{"ppo.n_steps": 64}``) are split."""
    out: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if isinstance(value, Mapping):
            value = normalise_overrides(value) if "." not in key else dict(value)
        if "." in key:
            nested: dict[str, Any] = {}
            set_dotted(nested, _split_key(key), value)
            out = deep_merge(out, nested)
        else:
            out = deep_merge(out, {key: value})
    return out


def load_file(path: str | os.PathLike) -> dict[str, Any]:
    """A TOML (``.toml``) or YAML (``.yaml``/``.yml``) config file as a dict."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist or is not a file.")
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {str(p)!r} cannot be read: {exc.strerror}.") from None
    except UnicodeDecodeError as exc:
        line = p.read_bytes()[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"config file {str(p)!r} is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} on line "
            f"{line}); save it as UTF-8."
        ) from None
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError:
                data = yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        first = first_line(exc) or type(exc).__name__
        mark = getattr(exc, "problem_mark", None)
        if mark is not None:  # YAML: say what and where, as TOML's message does
            first = f"{getattr(exc, 'problem', None) or first} (at line {mark.line + 1}, column {mark.column + 1})"
        raise ConfigError(f"config file {str(p)!r} is not valid {suffix.lstrip('.') or 'TOML/YAML'}: {first}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a table of sections, got {type(data).__name__}.")
    check_expanded_size(data, f"config file {str(p)!r}")
    return data
