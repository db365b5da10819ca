"""Is a finished trial really finished? Checksums, checks and what a rerun can repair.

"Done" means verified, not just a word in ``status.json``: the status says done,
``evaluation.json`` is readable, and ``model.zip`` is intact (its SHA-256 equals
the one recorded when it was written; a folder written before checksums existed
gets a full zip CRC check instead). :func:`check_trial` says what is wrong with a
trial folder and what a rerun will do about it (:class:`TrialCheck.plan`):

* ``status.json`` unreadable, the rest intact: rebuilt from ``evaluation.json``
  (which records the fingerprint, steps and model checksum): nothing retrained;
* ``evaluation.json`` unreadable or changed, the model intact: re-evaluated from
  ``model.zip``;
* ``model.zip`` damaged or missing: retrained from the newest readable checkpoint
  (from scratch only when there is none).

Damaged files are never deleted: they are moved into ``<trial>/damaged/``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.evaluation import Evaluation
from drivefx_core.provenance import now_iso, read_json
from drivefx_core.trialfolder.names import (
    CONFIG_FILE,
    DAMAGED_DIR,
    EVALUATION_FILE,
    MODEL_FILE,
    STATUS_FILE,
)

_CHUNK = 1 << 20
_MODEL_MEMBERS = ("data", "policy.pth")  # what PPO.load needs from an SB3 zip


def sha256_file(path: str | os.PathLike) -> str | None:
    """The SHA-256 of a file (hex), or ``None`` if it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()


def read_json_file(path: Path) -> tuple[Any, str | None]:
    """``(value, None)``, or ``(None, why)``: missing, empty, truncated or not JSON."""
    if not path.exists():
        return None, "missing"
    try:
        text = path.read_bytes()
    except OSError as exc:
        return None, f"unreadable ({exc.strerror or type(exc).__name__})"
    if not text.strip():
        return None, "empty"
    try:
        return json.loads(text.decode("utf-8")), None
    except (UnicodeDecodeError, ValueError):
        return None, "not valid JSON (truncated or overwritten)"


def model_problem(path: Path, expected_sha256: str | None = None) -> str | None:
    """Why ``model.zip`` cannot be used, or ``None`` when it is intact."""
    if not path.is_file():
        return "missing"
    if expected_sha256:
        sha = sha256_file(path)
        if sha is None:
            return "unreadable"
        return None if sha == expected_sha256 else "changed since it was written (checksum differs)"
    try:  # no checksum on record (an older folder): every member's CRC, and what PPO.load reads
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if not all(m in names for m in _MODEL_MEMBERS):
                return "not an SB3 model (no data or policy.pth inside)"
            if zf.testzip() is not None:
                return "corrupt (a member fails its CRC check)"
            json.loads(zf.read("data"))
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return "truncated or not a zip file"
    return None


def model_timesteps(path: Path) -> int | None:
    """``num_timesteps`` recorded inside an SB3 model zip (no torch needed)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return int(json.loads(zf.read("data"))["num_timesteps"])
    except (OSError, zipfile.BadZipFile, ValueError, KeyError, TypeError, EOFError):
        return None


def evaluation_problem(record: Any) -> str | None:
    """Why a parsed ``evaluation.json`` cannot be used, or ``None``."""
    if not isinstance(record, dict):
        return "not an evaluation record"
    try:
        ev = Evaluation.from_dict(record)
        if not ev.episodes:
            return "holds no episodes"
        ev.aggregates()
    except (KeyError, TypeError, ValueError):
        return "not an evaluation record (fields missing)"
    return None


#: ``status.json`` fields the code reads as numbers, lists or tables (a wrong type used to crash)
_STATUS_TYPES: dict[str, tuple[type, ...]] = {
    "state": (str,), "phase": (str,), "checksums": (dict,), "attempts": (int,), "timesteps": (int,),
    "target_steps": (int,), "resumed_from": (int,), "train_seconds": (int, float),
    "eval_seconds": (int, float), "trained": (bool,), "fingerprint": (str,),
}
#: ``study.json`` fields read as lists or tables, and what their items must be
_STUDY_TYPES: dict[str, type] = {"arms": list, "trials": list, "seeds": list, "notices": list,
                                 "commands": list, "settings": dict}


def _wrong_type(record: dict[str, Any], types: dict[str, Any]) -> str | None:
    for key, kind in types.items():
        value = record.get(key)
        if value is None:
            continue
        if not isinstance(value, kind) or (isinstance(value, bool) and bool not in
                                           (kind if isinstance(kind, tuple) else (kind,))):
            return f"{key} is {type(value).__name__} {value!r:.40}"
    return None


def status_problem(record: Any) -> str | None:
    """Why a parsed ``status.json`` cannot be used, or ``None``."""
    if not isinstance(record, dict):
        return "not a status record"
    wrong = _wrong_type(record, _STATUS_TYPES)
    return f"not a status record ({wrong})" if wrong else None


def usable_status(record: Any) -> dict[str, Any]:
    """A parsed ``status.json`` that the code can read, or ``{}`` (a damaged one starts afresh)."""
    return record if status_problem(record) is None else {}


def study_record_problem(record: Any) -> str | None:
    """Why a parsed ``study.json`` cannot be used, or ``None`` (then it is rebuilt from the trials)."""
    if not isinstance(record, dict):
        return "not a study record"
    wrong = _wrong_type(record, _STUDY_TYPES)
    if wrong:
        return f"not a study record ({wrong})"
    if not all(isinstance(a, dict) and isinstance(a.get("label"), str) for a in record.get("arms") or []):
        return "not a study record (an arm without a label)"
    if not all(isinstance(t, dict) and isinstance(t.get("label"), str) and isinstance(t.get("seed"), int)
               and isinstance(t.get("folder"), str) for t in record.get("trials") or []):
        return "not a study record (a trial without label, seed or folder)"
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in record.get("seeds") or []):
        return "not a study record (seeds are not integers)"
    return None


@dataclass
class TrialCheck:
    """What :func:`check_trial` found in a trial folder."""

    folder: Path
    status: dict[str, Any] | None
    evaluation: dict[str, Any] | None
    problems: dict[str, str] = field(default_factory=dict)  # file name -> what is wrong
    model_ok: bool = False
    was_done: bool = False  # some file says the trial had finished

    @property
    def done(self) -> bool:
        """Finished and verified."""
        return self.was_done and not self.problems

    @property
    def damaged(self) -> bool:
        """Finished once, and something of it is damaged now."""
        return self.was_done and bool(self.problems)

    def describe(self) -> str:
        """``evaluation.json is not valid JSON (truncated or overwritten); model.zip is missing``."""
        return "; ".join(f"{name} is {why}" for name, why in self.problems.items())

    @property
    def plan(self) -> str:
        """What a rerun does: ``rebuild-status``, ``re-evaluate`` or ``retrain``."""
        if not self.model_ok:
            return "retrain"
        if EVALUATION_FILE in self.problems:
            return "re-evaluate"
        return "rebuild-status"

    def plan_text(self) -> str:
        return {
            "rebuild-status": "rebuild status.json from evaluation.json (nothing retrained)",
            "re-evaluate": "re-evaluate it from model.zip (nothing retrained)",
            "retrain": "retrain it from its newest readable checkpoint",
        }[self.plan]


def check_trial(folder: str | os.PathLike, *, model: bool = True) -> TrialCheck:
    """Check a trial folder's finished state (cheap: hashes, no torch).

    ``model=False`` leaves ``model.zip`` unchecked: for the results-only copy of a study
    (``drivefx export``), whose trials are done on their evaluation alone.
    """
    folder = Path(folder)
    status, status_why = read_json_file(folder / STATUS_FILE)
    if status is not None and (wrong := status_problem(status)):
        status, status_why = None, wrong
    record, ev_why = read_json_file(folder / EVALUATION_FILE)
    if ev_why is None:
        ev_why = evaluation_problem(record)
    if ev_why is not None:
        record = None
    sums = (status or {}).get("checksums") or {}
    said_done = bool(status and status.get("state") == "done")
    check = TrialCheck(folder, status, record)
    # evidence that the trial had finished: its status, or a readable evaluation
    check.was_done = said_done or record is not None
    if not check.was_done:
        return check
    if status_why is not None:
        check.problems[STATUS_FILE] = status_why
    elif not said_done:
        check.problems[STATUS_FILE] = f"saying {status.get('state')!r} next to a finished evaluation"
    if ev_why is not None:
        check.problems[EVALUATION_FILE] = ev_why
    elif sums.get(EVALUATION_FILE) and sha256_file(folder / EVALUATION_FILE) != sums[EVALUATION_FILE]:
        check.problems[EVALUATION_FILE] = "changed since it was written (checksum differs)"
    if not model:
        return check
    expected = sums.get(MODEL_FILE) or (record or {}).get("model_sha256")
    why = model_problem(folder / MODEL_FILE, expected)
    check.model_ok = why is None
    if why is not None:
        check.problems[MODEL_FILE] = why
    return check


def move_aside(folder: Path, name: str) -> Path | None:
    """Move a damaged file into ``<folder>/damaged/`` (time-stamped); never delete it."""
    src = folder / name
    if not src.exists():
        return None
    d = folder / DAMAGED_DIR
    d.mkdir(exist_ok=True)
    stamp = now_iso().replace(":", "").replace("+0000", "Z")
    dst = d / f"{name}.{stamp}"
    i = 1
    while dst.exists():
        dst, i = d / f"{name}.{stamp}.{i}", i + 1
    with contextlib.suppress(OSError):
        os.replace(src, dst)
        return dst
    return None


def rebuilt_status(check: TrialCheck, spec_fingerprint: str, target_steps: int) -> dict[str, Any]:
    """A ``status.json`` for a finished trial whose status was lost, from what survived."""
    ev = check.evaluation or {}
    old = usable_status(read_json(check.folder / STATUS_FILE))
    model = check.folder / MODEL_FILE
    steps = ev.get("timesteps") or model_timesteps(model) or target_steps
    return {
        **old,
        "format": 1,
        "state": "done",
        "phase": "done",
        "label": ev.get("label", old.get("label")),
        "extractor": ev.get("extractor", old.get("extractor")),
        "seed": ev.get("seed", old.get("seed")),
        "fingerprint": spec_fingerprint,
        "target_steps": target_steps,
        "attempts": int(old.get("attempts") or 1),
        "timesteps": int(steps),
        "trained": True,
        "train_seconds": ev.get("train_seconds", old.get("train_seconds")),
        "eval_seconds": ev.get("eval_seconds", old.get("eval_seconds")),
        "error": None,
        "finished": old.get("finished") or now_iso(),
        "checksums": {MODEL_FILE: sha256_file(model),
                      EVALUATION_FILE: sha256_file(check.folder / EVALUATION_FILE),
                      CONFIG_FILE: sha256_file(check.folder / CONFIG_FILE)},
        "repaired": f"{now_iso()}: status.json rebuilt from evaluation.json and model.zip",
        "updated": now_iso(),
    }


__all__ = [
    "DAMAGED_DIR",
    "evaluation_problem",
    "TrialCheck",
    "check_trial",
    "model_problem",
    "model_timesteps",
    "move_aside",
    "read_json_file",
    "rebuilt_status",
    "sha256_file",
    "status_problem",
    "study_record_problem",
    "usable_status",
]
