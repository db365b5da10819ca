"""``drivefx list-extractors``, ``drivefx describe`` and ``drivefx plugins``."""

from __future__ import annotations

import inspect
import json
import os
from typing import Any

import click
import torch
from rich.console import Console
from rich.table import Table

from drivefx_core.cli.tables import Column, print_table
from drivefx_core.errors import ConfigError, DrivefxError, first_line
from drivefx_core.extractor import DrivefxExtractor
from drivefx_core.introspect import count_parameters, flops_per_observation
from drivefx_core.model.extractor import image_space
from drivefx_core.model.weights import candidate_files
from drivefx_core.numbers import human
from drivefx_core.options import PAPER_OBS_SHAPE
from drivefx_core.registry import get_registry
from drivefx_core.runtime.cache import cache_dir, read_cache, write_cache_entry
from drivefx_core.spec import ExtractorSpec

#: what ``describe`` accepts: at least one frame of 8x8 px; the largest is what memory holds
MIN_SIZE = 8


def _check_input(stack: int, size: int) -> None:
    """Sizes this machine can hold: ``--size 100000`` would take all memory before failing."""
    from drivefx_core.memory import check_fits, forward_bytes

    if stack < 1:
        raise ConfigError(f"--stack must be a positive integer (frames per observation), got {stack}.")
    if size < MIN_SIZE:
        raise ConfigError(f"--size must be an integer of at least {MIN_SIZE} pixels, got {size}.")
    # the observation space's bounds and sample (uint8), then a float32 forward pass
    check_fits(f"describe --stack {stack} --size {size}",
               3 * stack * size * size + forward_bytes((stack, size, size)),
               "pass a smaller --size or --stack")


def _row(spec: ExtractorSpec) -> dict[str, Any]:
    row: dict[str, Any] = {
        "name": spec.name,
        "family": spec.family,
        "plugin": spec.plugin,
        "distribution": spec.distribution,
        "version": spec.version,
        "params": None,
        "pretrained": spec.pretrained.tag if spec.pretrained else None,
        "adapter": spec.adapter.describe(),
        "summary": spec.summary,
        "status": "ok",
    }
    try:
        row["params"] = paper_parameters(spec, _count_params)
    except Exception as exc:  # a plugin's factory bug must not hide the others
        row["status"] = f"build error: {type(exc).__name__}: {exc}"
    return row


#: the cache file of :func:`paper_parameters`, in drivefx's cache folder
PARAMS_CACHE_FILE = "params.json"


def _code_stamp(factory: Any) -> list[Any] | None:
    """Where ``factory``'s code is and the state of that file (None: unknown, never cached)."""
    obj = factory if inspect.isroutine(factory) or inspect.isclass(factory) else type(factory)
    try:
        path = inspect.getsourcefile(obj)
        st = os.stat(path) if path else None
    except (TypeError, OSError):
        return None
    return [path, st.st_mtime_ns, st.st_size] if st else None


def paper_parameters(spec: Any, count: Any) -> int:
    """``count(spec.name)``, the extractor's parameters at the paper's input, remembered.

    ``drivefx list-extractors`` builds every registered network to count it, about 10 s
    for the 17 built-ins on 2 cores; the count is kept in ``$DRIVEFX_CACHE_DIR/params.json``
    under the extractor's name, its plugin's distribution and version, torch's version and
    the path, modification time and size of the file that holds its factory: a new version
    or an edited plugin file is counted again. A factory whose file is unknown is counted
    every time.
    """
    stamp = _code_stamp(spec.factory)
    if stamp is None:
        return int(count(spec.name))
    key = repr([spec.name, spec.distribution, spec.version, torch.__version__, *stamp])
    path = cache_dir() / PARAMS_CACHE_FILE
    entry = read_cache(path).get(key)
    if isinstance(entry, dict) and isinstance(entry.get("params"), int):
        return entry["params"]
    n = int(count(spec.name))
    write_cache_entry(path, key, {"params": n})
    return n


def _count_params(name: str) -> int:
    """Parameters of the paper-sized extractor, built on the meta device (no memory, no compute)."""
    try:
        with torch.device("meta"):
            return count_parameters(DrivefxExtractor(image_space(PAPER_OBS_SHAPE), extractor=name))[0]
    except Exception:  # some factories do real-tensor work at build time
        return count_parameters(DrivefxExtractor(image_space(PAPER_OBS_SHAPE), extractor=name))[0]


def extractor_rows(pattern: str = "*") -> list[dict[str, Any]]:
    """Rows of ``list-extractors``: usable specs, then conflicts and broken plugins."""
    import fnmatch

    reg = get_registry()
    rows = [_row(s) for s in reg.list(pattern)]
    for name, plugins in sorted(reg.conflicts().items()):
        if fnmatch.fnmatchcase(name, pattern):
            rows.append(_problem(name, ", ".join(plugins), f"duplicate: registered by {' and '.join(plugins)}"))
    for name, plugin in sorted(reg.broken_extractors().items()):
        if fnmatch.fnmatchcase(name, pattern):
            rows.append(_problem(name, plugin, "broken: plugin hook raised"))
    for info in reg.plugins():
        if info.broken and not info.extractors:
            rows.append(_problem(f"{info.name}:*", info.name, f"broken: {info.error}"))
    return rows


def _problem(name: str, plugin: str, status: str) -> dict[str, Any]:
    return {
        "name": name, "family": "?", "plugin": plugin, "distribution": "", "version": "",
        "params": None, "pretrained": None, "adapter": "", "summary": "", "status": status,
    }


@click.command("list-extractors")
@click.argument("pattern", default="*")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list instead of a table.")
def list_extractors_command(pattern: str, as_json: bool) -> None:
    """List registered extractors whose name matches PATTERN (fnmatch, e.g. 'sam*')."""
    rows = extractor_rows(pattern)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    columns = [Column("name", keep=9), Column("family", keep=5), Column("plugin", keep=2),
               Column("params", "right", keep=6), Column("pretrained", keep=4),
               Column("adapter", keep=1, wrap=True), Column("summary", keep=7, wrap=True)]
    cells, styles = [], []
    for r in rows:
        ok = r["status"] == "ok"
        plugin = f"{r['plugin']} ({r['distribution']} {r['version']})".strip() if ok else r["plugin"]
        cells.append([r["name"], r["family"], plugin, human(r["params"]) if r["params"] else "-",
                      r["pretrained"] or "-", r["adapter"], r["summary"] if ok else r["status"]])
        styles.append(None if ok else "red")
    print_table(columns, cells, title=f"drivefx extractors ({pattern})", styles=styles,
                footnotes=["All fields of every extractor: drivefx list-extractors --json."] if rows else ())
    if not rows:
        click.echo(f"No extractor matches {pattern!r}; try `drivefx list-extractors`.")


@click.command("describe")
@click.argument("name")
@click.option("--stack", default=1, show_default=True, help="Frames per observation.")
@click.option("--size", default=150, show_default=True, help="Observation height and width.")
@click.option("--pretrained", is_flag=True, help="Describe the pretrained variant (needs local weights).")
def describe_command(name: str, stack: int, size: int, pretrained: bool) -> None:
    """Show NAME's adapter pipeline, layers, parameters and FLOPs."""
    _check_input(stack, size)
    spec = get_registry().get(name)
    try:
        ext = DrivefxExtractor(image_space((stack, size, size)), extractor=spec.name, pretrained=pretrained)
        total, trainable = count_parameters(ext)
        flops = flops_per_observation(ext, (stack, size, size))
    except DrivefxError:
        raise
    except Exception as exc:  # e.g. an input too small for the backbone's strides
        first = first_line(exc)
        raise ConfigError(
            f"extractor {spec.name!r} cannot take a ({stack}, {size}, {size}) input: "
            f"{type(exc).__name__}: {first[:200]}; try another --size or --stack."
        ) from None
    console = Console()
    console.print(f"[bold]{spec.name}[/bold]  ({spec.family}; plugin {spec.plugin}, {spec.distribution} {spec.version})")
    console.print(spec.summary)
    console.print(f"\n[bold]Input[/bold] uint8 ({stack}, {size}, {size}); adapter:")
    for i, step in enumerate(spec.adapter.steps(resize=False, normalise=ext.adapter.normalise), 1):
        console.print(f"  {i}. {step}")
    if spec.adapter.native_size:
        console.print(f"  (resize=True would first resize to native {spec.adapter.native_size})")
    table = Table(title="layers (top level)")
    table.add_column("module")
    table.add_column("type")
    table.add_column("params", justify="right")
    for part in ("backbone", "projection"):
        mod = getattr(ext, part)
        for child_name, child in (mod.named_children() if any(True for _ in mod.children()) else [("", mod)]):
            table.add_row(f"{part}.{child_name}".rstrip("."), type(child).__name__, human(count_parameters(child)[0]))
    console.print(table)
    console.print(f"params: {total:,} ({trainable:,} trainable); FLOPs per observation: {human(flops)}")
    console.print(f"features_dim: {ext.features_dim}")
    if spec.options:
        console.print("options: " + ", ".join(f"{k}={v!r}" for k, v in spec.options.items()))
    if spec.pretrained:
        files = ", ".join(str(p) for p in candidate_files(spec)) or "-"
        console.print(f"pretrained: {spec.pretrained.tag} from {spec.pretrained.source}; looked for in: {files}")


@click.command("plugins")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def plugins_command(as_json: bool) -> None:
    """List plugin distributions, their versions and hooks, and broken ones with their error."""
    infos = get_registry().plugins()
    if as_json:
        click.echo(json.dumps([vars(i) | {"broken": i.broken} for i in infos], indent=2))
        return
    columns = [Column("plugin", keep=9), Column("distribution", keep=5), Column("version", keep=4),
               Column("hooks", keep=1, wrap=True), Column("extractors", "right", keep=6),
               Column("status", keep=8, wrap=True)]
    print_table(columns, [[i.name, i.distribution, i.version, ", ".join(i.hooks), str(len(i.extractors)),
                           f"broken: {i.error}" if i.broken else "ok"] for i in infos],
                title="drivefx plugins", styles=["red" if i.broken else None for i in infos])

