"""Provenance and safe files: versions, command line, fingerprints, atomic writes.

Everything a trial folder records about *how* it was produced lives here, so a
RayExecutor worker writes exactly what the local executor writes.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import hashlib
import importlib.metadata as md
import io
import json
import os
import platform
import shlex
import socket
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any, NoReturn

from drivefx_core.errors import ConfigError
from drivefx_core.registry import get_registry
from drivefx_core.runtime.machine import cpu_bf16_flags, cpu_capability, cpu_model
from drivefx_core.version import __version__

# distribution name -> key in versions.json
_DISTRIBUTIONS = {
    "torch": "torch",
    "torchvision": "torchvision",
    "stable-baselines3": "stable_baselines3",
    "highway-env": "highway_env",
    "gymnasium": "gymnasium",
    "numpy": "numpy",
    "drivefx": "drivefx",
}


def now_iso() -> str:
    """The current UTC time, ISO 8601 with seconds."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _dist_version(name: str) -> str | None:
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None


def cpu_description() -> str:
    """The CPU model, torch's dispatch level and native-bf16 flags, e.g. ``AMD EPYC; AVX512;
    avx512_bf16``: what picks oneDNN's kernels. Two CPUs that differ here can train the same
    trial (same fingerprint, same code) to other results, since the kernels round differently
    and RL amplifies it (docs/reproducing-the-paper.md, "Same settings, another CPU")."""
    try:
        return "; ".join([cpu_model() or "unknown CPU", cpu_capability(), *cpu_bf16_flags()])
    except Exception:  # provenance must never stop a trial
        return "unknown"


@cache
def source_commit() -> str | None:
    """The git commit drivefx's own code runs from, ``"<sha>-dirty"`` with uncommitted edits
    to tracked files, or ``None`` where it is not a git checkout of drivefx (an installed wheel).

    The version number says which release; this says which code: the difference between two
    sittings of a study resumed after an edit. Cached: the code a process runs is the code it
    imported.
    """
    return checkout_commit(Path(__file__).resolve().parent)


def checkout_commit(package: Path) -> str | None:
    """:func:`source_commit` of the package folder ``package``: only a checkout whose top level
    holds this very folder counts, so a virtual environment inside some other repository does
    not lend drivefx that repository's commit."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(package), *args], capture_output=True,
                                  text=True, timeout=10, check=False)
        except (OSError, subprocess.SubprocessError):  # no git, a hung file system
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if not top or Path(top).resolve() / package.name != package.resolve():
        return None
    sha = git("rev-parse", "HEAD")
    if not sha:  # a repository without a commit yet
        return None
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return f"{sha}-dirty" if dirty else sha


def versions() -> dict[str, Any]:
    """Python, library and plugin versions of this process, its CPU and drivefx's git commit
    (:func:`source_commit`; written to ``versions.json`` and ``study.json``)."""
    out: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "host": socket.gethostname(),
        "cpu": cpu_description(),
    }
    for dist, key in _DISTRIBUTIONS.items():
        out[key] = _dist_version(dist)
    if out["drivefx"] is None:
        out["drivefx"] = __version__
    out["drivefx_commit"] = source_commit()
    try:
        import torch

        out["torch_threads"] = torch.get_num_threads()
        out["cuda"] = torch.version.cuda if torch.cuda.is_available() else None
    except Exception:  # pragma: no cover - torch is a hard dependency
        pass
    plugins = []
    try:
        for p in get_registry().plugins():
            plugins.append(
                {
                    "name": p.name,
                    "distribution": p.distribution,
                    "version": p.version,
                    "extractors": list(p.extractors),
                    "error": p.error,
                }
            )
    except Exception as exc:  # provenance must never stop a trial
        plugins.append({"error": f"registry unavailable: {type(exc).__name__}: {exc}"})
    out["plugins"] = plugins
    return out


def command_line(argv: Sequence[str] | None = None) -> list[str]:
    """The command line of this process (``sys.argv`` by default)."""
    return list(sys.argv if argv is None else argv)


def format_command(argv: Sequence[str]) -> str:
    """A shell-quoted command line."""
    return shlex.join([str(a) for a in argv])


def canonical_json(obj: Any) -> str:
    """Key-sorted, compact JSON: the input of :func:`fingerprint`."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def fingerprint(obj: Any) -> str:
    """A short, stable hash of a JSON-able object (16 hex digits of SHA-256)."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:16]


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def diff_keys(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Human-readable ``key: old -> new`` lines for the dotted keys that differ."""
    fo, fn = flatten(old), flatten(new)
    lines = []
    for key in sorted(set(fo) | set(fn)):
        a, b = fo.get(key, "<unset>"), fn.get(key, "<unset>")
        if canonical_json(a) != canonical_json(b):
            lines.append(f"{key}: {json.dumps(a, default=str)} -> {json.dumps(b, default=str)}")
    return lines


def refuse_other_settings(subject: str, old: Mapping[str, Any], new: Mapping[str, Any], fix: str) -> NoReturn:
    """Raise the one-line ``ConfigError`` for a folder made with other settings.

    ``subject`` names the folder (``"study 'x' was run"``); the message lists the first
    three differing keys (:func:`diff_keys`) and ends with ``fix``.
    """
    diffs = diff_keys(old, new)
    what = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
    raise ConfigError(f"{subject} with other settings ({what or 'fingerprint differs'}); {fix}")


# -- atomic files ----------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give; mkstemp makes 0600 files


def _tmp_path(path: Path, suffix: str = ".tmp") -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    os.chmod(name, _FILE_MODE)
    return Path(name)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so readers see the old file or the new one, never half."""
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")


def atomic_save_model(model: Any, path: str | os.PathLike) -> None:
    """``model.save`` to a temporary ``.zip`` next to ``path``, then ``os.replace``."""
    path = Path(path)
    tmp = _tmp_path(path, ".tmp.zip")
    try:
        # our own file object: on a failed write (a full disk) it is closed here, so the
        # space of the unlinked temporary file comes back at once (a path left to SB3
        # stays open in the traceback's frames, and the status could not be written)
        with open(tmp, "wb") as fh:
            model.save(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read_json(path: str | os.PathLike) -> Any | None:
    """The JSON in ``path``, or ``None`` if it is missing or unreadable."""
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def read_csv(path: str | os.PathLike, *, complete_rows: bool = True) -> tuple[list[str], list[dict[str, str]]]:
    """``(fieldnames, rows)`` of a CSV log; ``([], [])`` when it is missing or unreadable.

    Rows with more cells than the header are dropped, and with ``complete_rows``
    also rows with fewer (a line cut short by a crash); NUL bytes are ignored.
    """
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
        reader = csv.DictReader(io.StringIO(text.replace("\0", "")))
        rows = [r for r in reader if None not in r
                and (not complete_rows or all(v is not None for v in r.values()))]
        return list(reader.fieldnames or []), rows
    except (OSError, csv.Error):  # a damaged log: nothing readable in it
        return [], []


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this host)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_start(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks since boot, from ``/proc``), or ``None``.

    With the pid, it names one process: a pid the system reused for another
    program has another start time.
    """
    try:
        with open(f"/proc/{int(pid)}/stat", encoding="utf-8", errors="replace") as fh:
            return fh.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError, ValueError):
        return None
