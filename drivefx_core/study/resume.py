"""Lock and resume policy: who may run a study folder, and what a rerun into it may change."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivefx_core import studylock
from drivefx_core.config import fingerprint_settings
from drivefx_core.errors import ConfigError
from drivefx_core.provenance import (
    atomic_write_json,
    diff_keys,
    fingerprint,
    now_iso,
    pid_alive,
    process_start,
    read_json,
    refuse_other_settings,
)
from drivefx_core.study.folders import LOCK_FILE, STUDY_FILE, export_source, is_export
from drivefx_core.study.record import StudyPlan
from drivefx_core.study.settings import comparable_settings
from drivefx_core.trial import check_trial_folder
from drivefx_core.trialfolder import CONFIG_FILE, STATUS_FILE, UNTRAINED_FILE
from drivefx_core.trialfolder.checks import (
    check_trial,
    evaluation_problem,
    read_json_file,
    study_record_problem,
)


def check_existing_study(plan: StudyPlan) -> None:
    out = plan.out
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output folder {str(out)!r} is a file, not a folder; pass a folder path with --out.")
    lock = read_json(out / LOCK_FILE)
    if isinstance(lock, dict) and lock.get("pid") != os.getpid() and _lock_holder_alive(lock, out / LOCK_FILE):
        raise ConfigError(
            f"study {str(out)!r} is being run by another drivefx process (pid {lock['pid']}); "
            "wait for it or stop it first."
        )
    if is_export(out):
        raise ConfigError(
            f"{str(out)!r} is an export of a study (results only, no models to resume from); run the "
            f"compare on {export_source(out)!r} instead, or use a new --out folder."
        )
    old = read_json(out / STUDY_FILE)
    if old is not None and study_record_problem(old):
        old = None
    if old is None and ((out / STUDY_FILE).exists() or any(out.glob(f"*/seed_*/{STATUS_FILE}"))):
        _recover_study_record(plan)  # damaged or deleted: the trial folders say what it held
    elif old is None:
        if (out / CONFIG_FILE).exists():
            raise ConfigError(
                f"{str(out)!r} is a trial folder (drivefx train); give the study its own --out folder."
            )
        if out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
            raise ConfigError(
                f"output folder {str(out)!r} is not empty and holds no drivefx study (study.json); "
                "use a new or empty --out folder."
            )
    elif (old.get("settings_fingerprint") != fingerprint(plan.settings)
          and fingerprint(comparable_settings(old.get("settings") or {})) != fingerprint(plan.settings)):
        refuse_other_settings(
            f"study {str(out)!r} was run", comparable_settings(old.get("settings") or {}), plan.settings,
            "rerun with the same settings to resume or extend it, or use another --out folder.",
        )
    for spec in plan.specs:
        check_trial_folder(spec)
        damage = check_trial(spec.out)
        if damage.damaged:
            plan.repairs.append(
                f"{spec.label} seed {spec.seed}: {damage.describe()}; this run will {damage.plan_text()}."
            )
        elif damage.done and (why := _untrained_problem(Path(spec.out))):
            plan.repairs.append(
                f"{spec.label} seed {spec.seed}: {UNTRAINED_FILE} is {why}; the trial stays done, and its "
                "untrained baseline is left out of the summary (the step-0 network was not kept)."
            )


def _untrained_problem(folder: Path) -> str | None:
    """Why a trial's ``evaluation_untrained.json`` (its step-0 baseline) is unusable, or ``None``
    (also when there is none: a resumed trial or an older folder)."""
    if not (folder / UNTRAINED_FILE).exists():
        return None
    record, why = read_json_file(folder / UNTRAINED_FILE)
    return why or evaluation_problem(record)


def _recover_study_record(plan: StudyPlan) -> None:
    """``study.json`` is unreadable: rebuild it from the trial folders when they agree with
    the requested settings (the damaged file goes to ``damaged/``); else one-line error."""
    out = plan.out
    want = fingerprint(fingerprint_settings(plan.config))
    planned = {str(Path(s.out).relative_to(out)) for s in plan.specs}
    arms: dict[str, dict[str, Any]] = {}
    trials: list[dict[str, Any]] = []
    for cfg_path in sorted(out.glob(f"*/seed_*/{CONFIG_FILE}")):
        meta = read_json(cfg_path)
        folder = str(cfg_path.parent.relative_to(out))
        if not isinstance(meta, dict) or not isinstance(meta.get("settings"), dict):
            continue  # a damaged trial config: check_trial_folder judges the planned ones
        kwargs = plan.config.extractor_kwargs(meta.get("extractor", ""),
                                              pretrained=True if meta.get("pretrained") else None)
        same = fingerprint(meta["settings"].get("config")) == want and (
            folder in planned or fingerprint(dict(meta.get("extractor_kwargs", {}))) == fingerprint(kwargs))
        if not same:
            diffs = diff_keys(meta["settings"].get("config", {}), fingerprint_settings(plan.config))
            what = "; ".join(diffs[:2]) or "extractor options differ"
            raise ConfigError(
                f"{str(out / STUDY_FILE)!r} is {'unreadable' if (out / STUDY_FILE).exists() else 'missing'} "
                f"and trial {folder} was made with other "
                f"settings ({what}): rerun with its settings to rebuild study.json, or use another "
                "--out folder."
            )
        label = meta.get("label") or meta.get("extractor")
        arms.setdefault(label, {"label": label, "extractor": meta.get("extractor"),
                                "pretrained": bool(meta.get("pretrained")),
                                "folder": str(Path(folder).parent)})
        trials.append({"label": label, "extractor": meta.get("extractor"), "seed": meta.get("seed"),
                       "folder": folder, "fingerprint": meta.get("fingerprint")})
    plan.recovered = {"arms": list(arms.values()), "trials": trials,
                      "seeds": sorted({t["seed"] for t in trials})}
    why = "unreadable" if (out / STUDY_FILE).exists() else "missing"
    plan.repairs.append(
        f"{STUDY_FILE} is {why}: rebuilt from the {len(trials)} trial folder(s) that match these "
        f"settings (the damaged file is kept in {out / 'damaged'})."
    )


def lock_holder(path: Path) -> int | None:
    """The pid of the drivefx run that holds the study lock ``path`` now (None: no run holds it)."""
    lock = read_json(path)
    if isinstance(lock, dict) and _lock_holder_alive(lock, path):
        return int(lock["pid"])
    return None


def _lock_holder_alive(lock: Mapping[str, Any], path: Path) -> bool:
    """The drivefx run that wrote ``lock`` still runs (same host, pid and start time).

    A pid alone is not enough: after a crash or a reboot the system gives it to
    another program, and the study would stay locked for no reason.
    """
    try:
        pid = int(lock.get("pid", 0))
    except (TypeError, ValueError):
        return False
    if lock.get("host") != _host() or not pid_alive(pid):
        return False
    if lock.get("flock") and (held := studylock.is_held(path)) is not None:
        return held  # the run holds it while it runs: the kernel's answer, whatever the pid
    started, now = lock.get("started"), process_start(pid)
    if started is not None and now is not None and str(started) != now:
        return False  # the pid was given to another process
    return studylock.runs_drivefx(pid) is not False  # an older lock: the program must be drivefx


def _host() -> str:
    import socket

    return socket.gethostname()


@contextlib.contextmanager
def study_lock(out: Path):
    """Hold ``study.lock`` (pid, host, process start) while the study runs in this process."""
    path = out / LOCK_FILE
    atomic_write_json(path, {"pid": os.getpid(), "host": _host(), "since": now_iso(),
                             "started": process_start(os.getpid()), "flock": studylock.fcntl is not None})
    fd = studylock.hold(path)  # held until the run ends, however it ends
    try:
        yield
    finally:
        studylock.release(fd)
        with contextlib.suppress(OSError):
            lock = read_json(path) or {}
            if lock.get("pid") == os.getpid():
                path.unlink()
