"""Studies: every (extractor, seed) trial of a comparison, resumable, and their summary.

Python API (what ``drivefx train`` / ``drivefx compare`` call)::

    from drivefx_core.study import compare
    summary = compare(["nature_cnn", "sam_msnet"], steps=20_000, seeds=3, scenario="paper",
                      out="studies/demo", overrides={"ppo.n_steps": 512})
    print(summary.to_markdown())

Folder of a study::

    <out>/study.json            settings, fingerprint, arms, seeds, trials, every command line
    <out>/summary.csv|.md       one row per extractor (arm): seeds done, return and survival
                                mean with a 95% stratified-bootstrap interval over seeds (the
                                report's method; none below 3 seeds), crash/off-road rates, time
    <out>/<arm>/seed_<k>/       one trial folder each (see drivefx_core.trial)

Rules for a rerun into an existing folder: finished trials are skipped, the others
resume from their last checkpoint. The settings that decide results (everything but
``study.*`` and the cosmetic ``train.progress``/``checkpoint_freq``/``keep_checkpoints``/
``torch_threads``) must be identical, otherwise the run is refused before training;
with identical settings new extractors or seeds may be added to the study.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import statistics
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.baselines import LABELS as SCRIPTED_LABELS
from drivefx_core.baselines import (
    UNTRAINED_FILE,
    ensure_baselines,
    paired_improvement,
    read_baselines,
)
from drivefx_core.config import (
    PAPER_EXTRACTORS,
    Config,
    check_device,
    check_trial_seed,
    deep_merge,
    fingerprint_settings,
    load_config,
    normalise_overrides,
    resolve_rollout,
)
from drivefx_core.errors import (
    ConfigError,
    DiskFullError,
    DrivefxError,
    did_you_mean,
    disk_full_cause,
    disk_full_message,
)
from drivefx_core.evaluation import Evaluation, env_options, eval_seeds, evaluate
from drivefx_core.executors import Executor, LocalExecutor, resolve_executor
from drivefx_core.extractor import (
    CORE_OPTIONS,
    DrivefxExtractor,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.integrity import check_trial, model_problem, move_aside
from drivefx_core.interrupt import stop_on_signals
from drivefx_core.model.weights import locate_weights
from drivefx_core.provenance import (
    atomic_write_json,
    atomic_write_text,
    command_line,
    diff_keys,
    fingerprint,
    now_iso,
    pid_alive,
    process_start,
    read_json,
    versions,
)
from drivefx_core.registry import get_registry
from drivefx_core.scenarios import get_scenario, make_env
from drivefx_core.speed import resolve_auto_options
from drivefx_core.trial import (
    TrialResult,
    TrialSpec,
    arm_folder,
    arm_label,
    check_trial_folder,
    is_done,
    make_trial_spec,
    read_result,
    run_trial,
)

STUDY_FILE = "study.json"
SUMMARY_CSV = "summary.csv"
SUMMARY_MD = "summary.md"
LOCK_FILE = "study.lock"
STUDY_FORMAT = 1

ConfigSource = str | os.PathLike | Config | Mapping[str, Any] | None


# -- planning and validation -------------------------------------------------


@dataclass
class Arm:
    """One summary row: an extractor, with or without pretrained weights."""

    label: str
    extractor: str
    pretrained: bool
    folder: str
    #: how the arm's "auto" speed options were made concrete (None: none was "auto")
    speed_decision: dict[str, Any] | None = None


@dataclass
class StudyPlan:
    out: Path
    config: Config  # resolved (n_steps/batch_size fitted to the run)
    arms: list[Arm]
    seeds: list[int]
    specs: list[TrialSpec]
    notices: list[str] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    command: list[str] = field(default_factory=list)
    repairs: list[str] = field(default_factory=list)  # one line per file a rerun repaired
    recovered: dict[str, Any] = field(default_factory=dict)  # study.json rebuilt from trial folders

    @property
    def pending(self) -> list[TrialSpec]:
        return [s for s in self.specs if not is_done(s.out)]


def build_config(
    config: ConfigSource = None,
    *,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> Config:
    """A validated config from a file path, a :class:`Config`, or a dict, plus overrides."""
    if isinstance(config, Config):
        base: Any = config.to_dict()
        path = None
    elif isinstance(config, Mapping):
        base, path = dict(config), None
    else:
        base, path = None, config
    if base is not None:
        Config.from_dict(base, source="config")
        merged = deep_merge(base, normalise_overrides(overrides)) if overrides else base
        return load_config(None, sets, merged, flags)
    return load_config(path, sets, overrides, flags)


def check_out_arg(out: str | os.PathLike | None, what: str = "--out") -> None:
    """An empty ``--out ''`` would write into the current folder: refuse it."""
    if out is not None and not str(out).strip():
        raise ConfigError(f"{what} is empty; pass a folder path (e.g. {what} studies/demo) or leave "
                          f"{what} out for the default folder.")


def _positive_int(value: Any, what: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{what} must be a positive integer, got {value!r}.")
    return value


def check_out_dir(out: str | os.PathLike, *, what: str = "output folder") -> Path:
    """Refuse an output path that is a file or cannot be written; create the folder."""
    p = Path(out).expanduser()
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} is a file, not a folder; pass a folder path with --out.")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{what} {str(p)!r} cannot be created: {str(parent)!r} is a file.")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".drivefx-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(
            f"{what} {str(p)!r} is not writable ({exc.strerror or type(exc).__name__}); "
            "choose another --out folder."
        ) from None
    return p


def _check_option_names(name: str, kwargs: Mapping[str, Any]) -> None:
    spec = get_registry().get(name)
    accepted = list(CORE_OPTIONS) + sorted(spec.options)
    for key in kwargs:
        if key not in accepted:
            raise ConfigError(
                f"extractor {name!r} has no option {key!r}.{did_you_mean(key, accepted)} "
                f"Its options: {', '.join(accepted)}. Set an option for one extractor only with "
                f"extractors.{name}.<option>=VALUE."
            )


def validate_extractor(name: str, kwargs: Mapping[str, Any], config: Config, obs_space: Any) -> None:
    """Everything about one extractor that can fail, checked without training.

    The registry name, option names (``policy_kwargs``), pretrained weights on disk,
    and one real build on the scenario's observation space (factories check values).
    """
    spec = get_registry().get(name)
    _check_option_names(spec.name, kwargs)
    checked = dict(kwargs)
    if checked.get("fused_adam") == "auto":  # a valid value; measured once at planning, not here
        checked["fused_adam"] = False
    policy_kwargs(spec.name, net_arch=config.net_arch(), **checked)
    if kwargs.get("pretrained") or kwargs.get("weights"):
        locate_weights(spec, kwargs.get("weights"))
    try:
        import torch

        # with pretrained weights, load them for real: a corrupt file or one of another
        # architecture is found here, not when each trial starts
        weights = bool(kwargs.get("pretrained") or kwargs.get("weights"))
        with torch.no_grad(), contextlib.nullcontext() if weights else loading_saved_model():
            DrivefxExtractor(obs_space, extractor=spec.name, **dict(kwargs))
    except DrivefxError:
        raise
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ConfigError(
            f"extractor {name!r} cannot be built with options {dict(kwargs)}: "
            f"{type(exc).__name__}: {first}"
        ) from None


def _observation_space(config: Config) -> Any:
    env = make_env(config.env.scenario, **env_options(config.env.stack_size, config.env.config))
    try:
        return env.observation_space
    finally:
        env.close()


def default_study_dir(config: Config) -> Path:
    """``studies/<scenario>_<steps>`` (``-pretrained`` appended for pretrained studies)."""
    suffix = "-pretrained" if config.study.pretrained else ""
    return Path("studies") / f"{config.env.scenario}_{config.train.steps}{suffix}"


def study_settings(config: Config) -> dict[str, Any]:
    """What every trial of a study shares; a rerun must match it exactly."""
    return {**fingerprint_settings(config), "extractor": asdict(config.extractor)}


def plan_study(
    extractors: Sequence[str] | None = None,
    *,
    steps: int | None = None,
    seeds: int | None = None,
    scenario: str | None = None,
    out: str | os.PathLike | None = None,
    config: ConfigSource = None,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    pretrained: bool | None = None,
    command: Sequence[str] | None = None,
    progress: bool = False,
    jobs: int | None = None,
) -> StudyPlan:
    """Validate everything and list the trials; nothing trains. Raises ``DrivefxError``."""
    check_out_arg(out)
    _positive_int(steps, "--steps")
    _positive_int(seeds, "--seeds")
    if extractors is not None and isinstance(extractors, str):
        extractors = [extractors]
    flags = {
        "train.steps": steps,
        "study.seeds": seeds,
        "env.scenario": scenario,
        "study.extractors": list(extractors) if extractors else None,
        "study.pretrained": pretrained,
        "study.jobs": jobs,
    }
    cfg = build_config(config, sets=sets, overrides=overrides, flags=flags)

    cfg.env.scenario = get_scenario(cfg.env.scenario).name
    cfg, notices = resolve_rollout(cfg)

    registry = get_registry()
    names = []
    for n in cfg.study.extractors:
        name = registry.get(n).name
        if name not in names:
            names.append(name)
    for n in cfg.extractors:
        if n not in names:
            try:
                registry.get(n)
            except DrivefxError:
                raise ConfigError(
                    f"extractors.{n}: unknown extractor {n!r}.{did_you_mean(n, registry.names())}"
                ) from None
    obs_space = _observation_space(cfg)
    if out is None:
        out = default_study_dir(cfg)
    out_p = Path(out).expanduser()
    recorded = _recorded_speed_decisions(out_p)
    arms: list[Arm] = []
    pre_args: dict[str, bool | None] = {}
    arm_kwargs: dict[str, dict[str, Any]] = {}
    for name in names:
        want = cfg.study.pretrained
        has = registry.get(name).pretrained is not None
        if want and not has:
            notices.append(
                f"{name} has no pretrained weights: it trains from scratch (as in the paper's Fig. 7)."
            )
        pre_arg = True if (want and has) else None
        kwargs = cfg.extractor_kwargs(name, pretrained=pre_arg)
        validate_extractor(name, kwargs, cfg, obs_space)
        pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
        label = arm_label(name, pre)
        kwargs, decision = _concrete_speed(name, label, kwargs, cfg, obs_space, recorded.get(label), out_p)
        arms.append(Arm(label, name, pre, arm_folder(name, pre), decision))
        pre_args[name] = pre_arg
        arm_kwargs[name] = kwargs
    seed_list = [check_trial_seed(cfg.study.first_seed + i) for i in range(cfg.study.seeds)]
    argv = list(command) if command is not None else command_line()
    specs: list[TrialSpec] = []
    total = len(arms) * len(seed_list)
    # Seed by seed, not arm by arm: a study stopped part-way (or cut to a time budget)
    # has every arm at the same number of seeds, give or take one, never one arm complete
    # and another missing.
    for s in seed_list:
        for a in arms:
            specs.append(
                make_trial_spec(
                    a.extractor, s, out_p / a.folder / f"seed_{s}", cfg,
                    pretrained=pre_args[a.extractor],
                    notices=notices, command=argv, progress=progress,
                    description=f"[{len(specs) + 1}/{total}] {a.label} seed {s}",
                    extractor_kwargs=arm_kwargs[a.extractor], speed_decision=a.speed_decision,
                )
            )
    plan = StudyPlan(out_p, cfg, arms, seed_list, specs, notices, study_settings(cfg), argv)
    _check_existing_study(plan)
    check_out_dir(out_p)
    return plan


def _recorded_speed_decisions(out: Path) -> dict[str, dict[str, Any]]:
    """The per-arm speed decisions an existing study.json holds (label -> decision)."""
    old = read_json(out / STUDY_FILE) if out.is_dir() else None
    if not isinstance(old, dict):
        return {}
    return {a["label"]: a["speed_decision"] for a in old.get("arms", [])
            if isinstance(a, dict) and a.get("speed_decision") and "label" in a}


def _concrete_speed(
    name: str,
    label: str,
    kwargs: dict[str, Any],
    cfg: Config,
    obs_space: Any,
    recorded: Mapping[str, Any] | None,
    where: Path,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """An arm's kwargs with "auto" speed options decided once, for every seed of the arm.

    A study that already decided for this arm on another machine (or another
    torch, thread count...) and now decides differently is refused, like any
    other change of settings: its finished seeds ran with the recorded values.
    """
    concrete, decision = resolve_auto_options(
        name, kwargs, tuple(obs_space.shape), cfg.ppo.device,
        torch_threads=cfg.train.torch_threads, recorded=recorded,
    )
    if decision and recorded and recorded.get("request") == decision["request"] \
            and recorded.get("concrete") != decision["concrete"]:
        was, now = recorded["concrete"], decision["concrete"]
        changes = ", ".join(f"{k}: {was.get(k)!r} -> {now.get(k)!r}" for k in now if was.get(k) != now.get(k))
        pinned = " ".join(f"--set extractor.{k}={str(v).lower() if isinstance(v, bool) else v}"
                          for k, v in was.items())
        raise ConfigError(
            f"{str(where)!r}: the 'auto' speed options of {label} now resolve differently ({changes}) "
            f"than when its trials ran; to resume, pin them with {pinned}, or use another --out folder."
        )
    return concrete, decision


def _check_existing_study(plan: StudyPlan) -> None:
    out = plan.out
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output folder {str(out)!r} is a file, not a folder; pass a folder path with --out.")
    lock = read_json(out / LOCK_FILE)
    if isinstance(lock, dict) and lock.get("pid") != os.getpid() and _lock_holder_alive(lock):
        raise ConfigError(
            f"study {str(out)!r} is being run by another drivefx process (pid {lock['pid']}); "
            "wait for it or stop it first."
        )
    old = read_json(out / STUDY_FILE)
    if old is not None and not isinstance(old, dict):
        old = None
    if old is None and ((out / STUDY_FILE).exists() or any(out.glob("*/seed_*/status.json"))):
        _recover_study_record(plan)  # damaged or deleted: the trial folders say what it held
    elif old is None:
        if (out / "config.json").exists():
            raise ConfigError(
                f"{str(out)!r} is a trial folder (drivefx train); give the study its own --out folder."
            )
        if out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
            raise ConfigError(
                f"output folder {str(out)!r} is not empty and holds no drivefx study (study.json); "
                "use a new or empty --out folder."
            )
    elif old.get("settings_fingerprint") != fingerprint(plan.settings):
        diffs = diff_keys(old.get("settings", {}), plan.settings)
        what = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
        raise ConfigError(
            f"study {str(out)!r} was run with other settings ({what or 'fingerprint differs'}); "
            "rerun with the same settings to resume or extend it, or use another --out folder."
        )
    for spec in plan.specs:
        check_trial_folder(spec)
        damage = check_trial(spec.out)
        if damage.damaged:
            plan.repairs.append(
                f"{spec.label} seed {spec.seed}: {damage.describe()}; this run will {damage.plan_text()}."
            )


def _recover_study_record(plan: StudyPlan) -> None:
    """``study.json`` is unreadable: rebuild it from the trial folders when they agree with
    the requested settings (the damaged file goes to ``damaged/``); else one-line error."""
    out = plan.out
    want = fingerprint(fingerprint_settings(plan.config))
    planned = {str(Path(s.out).relative_to(out)) for s in plan.specs}
    arms: dict[str, dict[str, Any]] = {}
    trials: list[dict[str, Any]] = []
    for cfg_path in sorted(out.glob("*/seed_*/config.json")):
        meta = read_json(cfg_path)
        folder = str(cfg_path.parent.relative_to(out))
        if not isinstance(meta, dict) or "settings" not in meta:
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


def _lock_holder_alive(lock: Mapping[str, Any]) -> bool:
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
    started, now = lock.get("started"), process_start(pid)
    if started is not None and now is not None:
        return str(started) == now
    try:  # a lock without a start time: at least the program must be Python (drivefx)
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read()
    except OSError:
        return True  # no /proc here: trust the pid
    return b"python" in cmd or b"drivefx" in cmd


def _host() -> str:
    import socket

    return socket.gethostname()


# -- running -----------------------------------------------------------------


def write_study_record(plan: StudyPlan) -> dict[str, Any]:
    """Create or extend ``study.json`` (arms, seeds and trials are the union over runs)."""
    path = plan.out / STUDY_FILE
    old = read_json(path)
    if not isinstance(old, dict):
        if path.exists():  # damaged (plan_study checked the trial folders): keep it aside

            move_aside(plan.out, STUDY_FILE)
        old = plan.recovered
    arms = {a["label"]: a for a in old.get("arms", [])}
    for a in plan.arms:
        rec = arms.setdefault(a.label, asdict(a))
        if a.speed_decision and not rec.get("speed_decision"):
            rec["speed_decision"] = a.speed_decision
    trials = {(t["label"], t["seed"]): t for t in old.get("trials", [])}
    for s in plan.specs:
        trials.setdefault(
            (s.label, s.seed),
            {"label": s.label, "extractor": s.extractor, "seed": s.seed,
             "folder": str(Path(s.out).relative_to(plan.out)), "fingerprint": s.fingerprint},
        )
    seeds = sorted(set(old.get("seeds", [])) | set(plan.seeds))
    record = {
        "format": STUDY_FORMAT,
        "created": old.get("created", now_iso()),
        "updated": now_iso(),
        "scenario": plan.config.env.scenario,
        "steps": plan.config.train.steps,
        "arms": list(arms.values()),
        "seeds": seeds,
        "trials": sorted(trials.values(), key=lambda t: (list(arms).index(t["label"]), t["seed"])),
        "settings_fingerprint": fingerprint(plan.settings),
        "settings": plan.settings,
        "notices": sorted(set(old.get("notices", [])) | set(plan.notices)),
        "config": plan.config.to_dict(),
        "commands": [*old.get("commands", []), {"time": now_iso(), "argv": plan.command}],
        "versions": versions(),
    }
    atomic_write_json(path, record)
    return record


@contextlib.contextmanager
def _study_lock(out: Path):
    path = out / LOCK_FILE
    atomic_write_json(path, {"pid": os.getpid(), "host": _host(), "since": now_iso(),
                             "started": process_start(os.getpid())})
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            lock = read_json(path) or {}
            if lock.get("pid") == os.getpid():
                path.unlink()


def run_study(
    plan: StudyPlan,
    executor: Executor | str | None = None,
    on_result: Callable[[TrialResult], None] | None = None,
) -> Summary:
    """Run the plan's unfinished trials with ``executor`` and write the summary files.

    The local executor (the default) runs ``study.jobs`` trials at once, each in its own
    process (:class:`drivefx_core.executors.pool.LocalPoolExecutor`).
    """
    executor = resolve_executor(executor, jobs=plan.config.study.jobs, n_envs=plan.config.train.n_envs)
    try:
        write_study_record(plan)
        with stop_on_signals(), _study_lock(plan.out):
            try:
                executor.run(plan.specs, on_result)
                _scripted_baselines(plan.out)
            except BaseException:
                with contextlib.suppress(Exception):  # best effort: the first error is what counts
                    summarize(plan.out).write()
                raise
            summary = summarize(plan.out)
            summary.write()
    except OSError as exc:
        full = disk_full_cause(exc)
        if full is None or isinstance(exc, DrivefxError):
            raise
        raise DiskFullError(full.errno, disk_full_message(full, f"study {plan.out}")) from None
    return summary


def _scripted_baselines(out: Path) -> None:
    """Random-steering and lane-keeper rows (cached in baselines.json); a failure only warns."""
    try:
        ensure_baselines(out)
    except Exception as exc:  # a baseline must never cost a finished study its summary
        import warnings

        warnings.warn(f"no scripted baselines for {out}: {type(exc).__name__}: {exc}", stacklevel=2)


def compare(
    extractors: Sequence[str] | None = None,
    *,
    steps: int | None = None,
    seeds: int | None = None,
    scenario: str | None = None,
    out: str | os.PathLike | None = None,
    config: ConfigSource = None,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    pretrained: bool | None = None,
    executor: Executor | str | None = None,
    progress: bool = False,
    on_result: Callable[[TrialResult], None] | None = None,
    command: Sequence[str] | None = None,
    jobs: int | None = None,
) -> Summary:
    """Train and evaluate every (extractor, seed) and summarise them; resumable.

    :param extractors: registered names; ``None``: ``study.extractors`` (the paper's four).
    :param steps: training steps per trial (``train.steps``).
    :param seeds: number of seeds per extractor (``study.seeds``), seeds 0..K-1.
    :param scenario: scenario name (``env.scenario``).
    :param out: the study folder.
    :param config: a TOML/YAML path, a :class:`~drivefx_core.config.Config` or a dict.
    :param sets: ``--set`` strings (``"ppo.n_steps=256"``).
    :param overrides: a dict of dotted or nested keys, e.g. ``{"ppo.learning_rate": 1e-4}``.
    :param pretrained: pretrained variants where weights exist (the paper's Fig. 7).
    :param executor: an :class:`Executor`, or ``"local"`` (default) / ``"ray"``
        (:mod:`drivefx_core.executors`; docs/scaling.md).
    :param jobs: local executor: trials at once, each in its own process (``study.jobs``; 0 = auto).
    """
    executor = resolve_executor(executor, progress)  # before planning: a missing Ray fails fast
    plan = plan_study(
        extractors, steps=steps, seeds=seeds, scenario=scenario, out=out, config=config,
        sets=sets, overrides=overrides, pretrained=pretrained,
        command=command, progress=progress, jobs=jobs,
    )
    if isinstance(executor, LocalExecutor):  # trials run here (a Ray worker checks its own)
        check_device(plan.config.ppo.device)
    return run_study(plan, executor, on_result)


def plan_train(
    extractor: str,
    *,
    steps: int | None = None,
    seed: int | None = None,
    scenario: str | None = None,
    out: str | os.PathLike | None = None,
    config: ConfigSource = None,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    command: Sequence[str] | None = None,
    progress: bool = False,
) -> TrialSpec:
    """Validate a single trial (``drivefx train``) and return its spec; nothing trains."""
    check_out_arg(out)
    _positive_int(steps, "--steps")
    seed = check_trial_seed(0 if seed is None else seed)
    cfg = build_config(config, sets=sets, overrides=overrides,
                       flags={"train.steps": steps, "env.scenario": scenario})

    cfg.env.scenario = get_scenario(cfg.env.scenario).name
    check_device(cfg.ppo.device)  # trains here: a missing GPU is an error, not a CPU run
    cfg, notices = resolve_rollout(cfg)
    name = get_registry().get(extractor).name
    kwargs = cfg.extractor_kwargs(name)
    obs_space = _observation_space(cfg)
    validate_extractor(name, kwargs, cfg, obs_space)
    pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
    if out is None:
        out = Path("runs") / f"{arm_folder(name, pre)}_seed{seed}"
    out = Path(out).expanduser()
    old = read_json(out / "config.json") if out.is_dir() else None
    recorded = old.get("speed_decision") if isinstance(old, dict) else None
    kwargs, decision = _concrete_speed(name, arm_label(name, pre), kwargs, cfg, obs_space, recorded, out)
    spec = make_trial_spec(
        name, seed, out, cfg, notices=notices,
        command=list(command) if command is not None else command_line(), progress=progress,
        extractor_kwargs=kwargs, speed_decision=decision,
    )
    check_trial_folder(spec)
    check_out_dir(spec.out, what="trial folder")
    return spec


def train(extractor: str, **kwargs: Any) -> TrialResult:
    """Train and evaluate one trial (``plan_train`` arguments); resumes an unfinished folder."""
    return run_trial(plan_train(extractor, **kwargs))


# -- summary -----------------------------------------------------------------

def t95(df: int) -> float:
    """Two-sided 95% Student t quantile for ``df`` degrees of freedom (scipy)."""
    if df < 1:
        raise ValueError("df must be >= 1")
    from scipy.stats import t

    return float(t.ppf(0.975, df))


def mean_ci(values: Sequence[float]) -> tuple[float, tuple[float, float] | None]:
    """Mean and 95% t-interval over ``values`` (``None`` with fewer than 2 values)."""
    if not values:
        return math.nan, None
    m = float(statistics.fmean(values))
    if len(values) < 2:
        return m, None
    half = t95(len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    return m, (m - half, m + half)


#: fewer seeds than this: no interval (2 seeds made a t-interval 12.7 standard errors wide)
MIN_SEEDS_FOR_INTERVAL = 3


def seed_interval(values: Sequence[float]) -> tuple[float, tuple[float, float] | None]:
    """Mean over seeds and its 95% interval, by the report's method (one method for both).

    The percentile stratified bootstrap over seeds of ``drivefx_core.report.stats``
    (rliable, same resamples and random seed): the interval stays within the seeds'
    values, so survival is never negative. ``None`` with fewer than
    :data:`MIN_SEEDS_FOR_INTERVAL` seeds.
    """
    if not values:
        return math.nan, None
    m = float(statistics.fmean(values))
    if len(values) < MIN_SEEDS_FOR_INTERVAL:
        return m, None
    from drivefx_core.report.stats import aggregate  # scipy/arch load only here

    est = aggregate({"arm": dict(enumerate(values))})["arm"].estimates["mean"]
    return m, est.ci


@dataclass
class SummaryRow:
    label: str
    extractor: str
    pretrained: bool
    seeds_done: int
    seeds_total: int
    return_mean: float
    return_ci: tuple[float, float] | None
    survival_s_mean: float
    survival_s_ci: tuple[float, float] | None
    crash_rate: float
    off_road_rate: float
    train_time_s_mean: float
    per_seed: dict[int, dict[str, float]] = field(default_factory=dict)
    kind: str = "arm"  # arm | baseline (untrained network, random steering, lane keeper)
    #: arms: survival trained minus untrained, paired by seed (baselines.paired_improvement)
    vs_untrained: dict[str, Any] | None = None


@dataclass
class Summary:
    """One row per arm (extractor), computed from the trial folders of a study."""

    out: str
    scenario: str
    steps: int
    episodes: int
    rows: list[SummaryRow]  # the arms
    missing: list[dict[str, Any]]  # trials not done: label, seed, state, error, folder
    baselines: list[SummaryRow] = field(default_factory=list)  # drivefx_core.baselines

    def row(self, label: str) -> SummaryRow:
        for r in self.rows:
            if r.label == label:
                return r
        raise KeyError(label)

    CSV_FIELDS = (
        "extractor", "base_extractor", "pretrained", "seeds_done", "seeds_total",
        "return_mean", "return_ci95_low", "return_ci95_high",
        "survival_s_mean", "survival_s_ci95_low", "survival_s_ci95_high",
        "crash_rate", "off_road_rate", "train_time_s_mean", "not_done",
        "kind", "survival_vs_untrained_ratio", "survival_vs_untrained_diff_s",
        "survival_vs_untrained_diff_ci95_low", "survival_vs_untrained_diff_ci95_high",
    )

    def csv_rows(self) -> list[dict[str, Any]]:
        out = []
        for r in [*self.rows, *self.baselines]:
            missing = [f"seed {m['seed']}: {m['state']}" for m in self.missing if m["label"] == r.label]
            vs = r.vs_untrained or {}
            out.append({
                "extractor": r.label,
                "base_extractor": r.extractor,
                "pretrained": r.pretrained,
                "seeds_done": r.seeds_done,
                "seeds_total": r.seeds_total,
                "return_mean": _num(r.return_mean),
                "return_ci95_low": _ci(r.return_ci, 0),
                "return_ci95_high": _ci(r.return_ci, 1),
                "survival_s_mean": _num(r.survival_s_mean),
                "survival_s_ci95_low": _ci(r.survival_s_ci, 0),
                "survival_s_ci95_high": _ci(r.survival_s_ci, 1),
                "crash_rate": _num(r.crash_rate),
                "off_road_rate": _num(r.off_road_rate),
                "train_time_s_mean": _num(r.train_time_s_mean),
                "not_done": "; ".join(missing),
                "kind": r.kind,
                "survival_vs_untrained_ratio": _num(vs.get("ratio")),
                "survival_vs_untrained_diff_s": _num(vs.get("difference")),
                "survival_vs_untrained_diff_ci95_low": _ci(vs.get("ci95"), 0),
                "survival_vs_untrained_diff_ci95_high": _ci(vs.get("ci95"), 1),
            })
        return out

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(self.CSV_FIELDS), lineterminator="\n")
        w.writeheader()
        w.writerows(self.csv_rows())
        return buf.getvalue()

    def table_rows(self) -> list[list[str]]:
        """Display cells: extractor, seeds, return, survival, crash, off-road, train time, vs untrained."""
        out = []
        for r in [*self.rows, *self.baselines]:
            out.append([
                r.label,
                f"{r.seeds_done}/{r.seeds_total}",
                _fmt_ci(r.return_mean, r.return_ci, 2, r.seeds_done),
                _fmt_ci(r.survival_s_mean, r.survival_s_ci, 1, r.seeds_done),
                _pct(r.crash_rate),
                _pct(r.off_road_rate),
                "n/a" if math.isnan(r.train_time_s_mean) else _duration(r.train_time_s_mean),
                _fmt_vs(r.vs_untrained) if r.kind == "arm" else "baseline",
            ])
        return out

    HEADERS = ("extractor", "seeds done", "return (95% CI)", "survival s (95% CI)",
               "crash rate", "off-road rate", "train time", "survival vs untrained")

    def to_markdown(self) -> str:
        lines = [
            f"# Study summary: {self.scenario}, {self.steps:,} steps",
            "",
            f"Mean over seeds of each trial's evaluation ({self.episodes} episodes, deterministic "
            "actions, fixed evaluation seeds); 95% CI: percentile stratified bootstrap over seeds "
            f"(rliable, as in the report), given from {MIN_SEEDS_FOR_INTERVAL} seeds on: fewer are "
            "too few for an interval. Baseline rows (same races): each arm's network before training "
            "(untrained, one per seed), uniform random steering (one random stream per seed) and a "
            "scripted lane keeper on the true state (deterministic: one run). Survival vs untrained: "
            "ratio of mean survival, and trained minus untrained paired by seed with a 95% bootstrap CI.",
            "",
            "| " + " | ".join(self.HEADERS) + " |",
            "|" + "|".join("---" for _ in self.HEADERS) + "|",
        ]
        lines += ["| " + " | ".join(cells) + " |" for cells in self.table_rows()]
        if self.missing:
            lines += ["", "## Failed or missing trials", ""]
            for m in self.missing:
                err = f": {m['error']}" if m.get("error") else ""
                lines.append(f"- {m['label']} seed {m['seed']} ({m['folder']}): {m['state']}{err}")
        return "\n".join(lines) + "\n"

    def rich_table(self):
        from rich.table import Table

        t = Table(title=f"{self.scenario}, {self.steps:,} steps, {self.episodes} eval episodes")
        for h in self.HEADERS:
            t.add_column(h, justify="left" if h == "extractor" else "right",
                         no_wrap=h == "extractor")
        for cells in self.table_rows():
            t.add_row(*cells)
        return t

    def write(self) -> None:
        out = Path(self.out)
        atomic_write_text(out / SUMMARY_CSV, self.to_csv())
        atomic_write_text(out / SUMMARY_MD, self.to_markdown())

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _num(x: float) -> Any:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else repr(float(x))


def _ci(ci: tuple[float, float] | None, i: int) -> str:
    return "n/a" if ci is None else repr(float(ci[i]))


def _fmt_ci(m: float, ci: tuple[float, float] | None, nd: int, n: int | None = None) -> str:
    if math.isnan(m):
        return "n/a"
    if ci is None:
        return f"{m:.{nd}f} (n={n}: too few seeds for an interval)" if n else f"{m:.{nd}f} (CI n/a)"
    return f"{m:.{nd}f} [{ci[0]:.{nd}f}, {ci[1]:.{nd}f}]"


def _fmt_vs(vs: dict[str, Any] | None) -> str:
    if not vs or vs.get("difference") is None:
        return "n/a"
    ratio = "n/a" if vs.get("ratio") is None else f"x{vs['ratio']:.1f}"
    ci = vs.get("ci95")
    diff = f"{vs['difference']:+.1f} s" + (f" [{ci[0]:+.1f}, {ci[1]:+.1f}]" if ci else "")
    return f"{ratio} ({diff})"


def _pct(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{100 * x:.0f}%"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def summarize(out: str | os.PathLike) -> Summary:
    """The summary of the study in ``out``, read from its trial folders."""
    out = Path(out)
    study = read_json(out / STUDY_FILE)
    if study is None:
        raise ConfigError(f"{str(out)!r} is not a study folder (no readable study.json).")
    rows: list[SummaryRow] = []
    baselines: list[SummaryRow] = []
    missing: list[dict[str, Any]] = []
    for arm in study.get("arms", []):
        label = arm["label"]
        trials = [t for t in study.get("trials", []) if t["label"] == label]
        per_seed: dict[int, dict[str, float]] = {}
        for t in trials:
            folder = out / t["folder"]
            res = read_result(folder, label, arm["extractor"], t["seed"])
            if res.done and res.evaluation is not None:
                per_seed[t["seed"]] = {**res.evaluation, "train_seconds": res.train_seconds or math.nan}
            else:
                missing.append({"label": label, "seed": t["seed"], "state": res.state,
                                "error": res.error, "folder": t["folder"]})
        row = _summary_row(label, arm["extractor"], bool(arm.get("pretrained")), per_seed, len(trials))
        untrained = _untrained_per_seed(out, trials)
        if untrained:
            row.vs_untrained = paired_improvement(
                {s: v["mean_survival_s"] for s, v in per_seed.items()},
                {s: v["mean_survival_s"] for s, v in untrained.items()})
            baselines.append(_summary_row(f"untrained {label}", arm["extractor"], row.pretrained,
                                          untrained, len(trials), kind="baseline"))
        rows.append(row)
    for name, runs in read_baselines(out).items():
        if name in SCRIPTED_LABELS:
            per = {s: Evaluation.from_dict(ev).aggregates() for s, ev in runs.items() if "per_episode" in ev}
            baselines.append(_summary_row(SCRIPTED_LABELS[name], name, False, per, len(runs), kind="baseline"))
    cfg = study.get("config", {})
    return Summary(
        out=str(out), scenario=study.get("scenario", "?"), steps=int(study.get("steps", 0)),
        episodes=int(cfg.get("eval", {}).get("episodes", 0)), rows=rows, missing=missing,
        baselines=baselines,
    )


def _summary_row(label: str, extractor: str, pretrained: bool, per_seed: dict[int, dict[str, float]],
                 total: int, kind: str = "arm") -> SummaryRow:
    vals = list(per_seed.values())
    r_mean, r_ci = seed_interval([v["mean_return"] for v in vals])  # the report's method
    s_mean, s_ci = seed_interval([v["mean_survival_s"] for v in vals])
    return SummaryRow(
        label=label, extractor=extractor, pretrained=pretrained, seeds_done=len(vals), seeds_total=total,
        return_mean=r_mean, return_ci=r_ci, survival_s_mean=s_mean, survival_s_ci=s_ci,
        crash_rate=mean_ci([v["crash_rate"] for v in vals])[0],
        off_road_rate=mean_ci([v["off_road_rate"] for v in vals])[0],
        train_time_s_mean=mean_ci([v["train_seconds"] for v in vals if "train_seconds" in v])[0],
        per_seed=per_seed, kind=kind,
    )


def _untrained_per_seed(out: Path, trials: Sequence[Mapping[str, Any]]) -> dict[int, dict[str, float]]:
    """Seed -> aggregates of each trial's step-0 evaluation (evaluation_untrained.json)."""
    per: dict[int, dict[str, float]] = {}
    for t in trials:
        ev = read_json(out / t["folder"] / UNTRAINED_FILE)
        if isinstance(ev, dict) and ev.get("per_episode"):
            per[int(t["seed"])] = Evaluation.from_dict(ev).aggregates()
    return per


# -- evaluate a saved run ----------------------------------------------------


def evaluate_run(
    run: str | os.PathLike, episodes: int | None = None, out: str | os.PathLike | None = None
):
    """Evaluate ``run``'s ``model.zip`` on its scenario and evaluation seeds (``drivefx evaluate``)."""
    from stable_baselines3 import PPO

    run = Path(run).expanduser()
    if not run.is_dir():
        raise ConfigError(f"run {str(run)!r} is not a folder; pass a trial folder (it holds model.zip).")
    if (run / STUDY_FILE).exists():
        raise ConfigError(
            f"{str(run)!r} is a study folder; pass one of its trial folders, e.g. {str(run)}/<extractor>/seed_0."
        )
    meta = read_json(run / "config.json")
    if meta is None or "config" not in meta:
        raise ConfigError(f"{str(run)!r} has no readable config.json; it is not a drivefx trial folder.")
    model_path = run / "model.zip"
    if not model_path.is_file():
        raise ConfigError(
            f"{str(run)!r} has no model.zip (training did not finish); rerun its train/compare "
            "command to resume it."
        )

    status = read_json(run / "status.json")
    expected = ((status or {}).get("checksums") or {}).get("model.zip") if isinstance(status, dict) else None
    if why := model_problem(model_path, expected):
        raise ConfigError(
            f"{str(model_path)!r} is {why}; rerun the train/compare command that made it: it "
            "retrains the model from the trial's newest checkpoint (the damaged file is kept)."
        )
    _positive_int(episodes, "--episodes")
    cfg = Config.from_dict(meta["config"])
    n = episodes or cfg.eval.episodes
    if out is not None:
        out = Path(out).expanduser()
        if out.is_dir():
            raise ConfigError(f"--out {str(out)!r} is a folder; pass a .json file path.")
        check_out_dir(out.parent if str(out.parent) else ".", what="folder of --out")
    try:
        with loading_saved_model():
            model = PPO.load(model_path, device="cpu")
    except DrivefxError:
        raise
    except Exception as exc:  # a zip that passes its CRCs but does not load
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ConfigError(
            f"{str(model_path)!r} cannot be loaded ({type(exc).__name__}: {first[:200]}); rerun the "
            "train/compare command that made it to retrain it from its newest checkpoint."
        ) from None
    ev = evaluate(
        model, cfg.env.scenario, seeds=eval_seeds(n, cfg.eval.first_seed),
        env_options=env_options(cfg.env.stack_size, cfg.env.config),
        deterministic=cfg.eval.deterministic,
    )
    if out is not None:
        atomic_write_json(out, {**ev.to_dict(), "run": str(run), "extractor": meta.get("extractor"),
                                "seed": meta.get("seed")})
    return ev


__all__ = [
    "PAPER_EXTRACTORS",
    "Arm",
    "Executor",
    "LocalExecutor",
    "StudyPlan",
    "Summary",
    "SummaryRow",
    "compare",
    "evaluate_run",
    "mean_ci",
    "plan_study",
    "seed_interval",
    "plan_train",
    "run_study",
    "summarize",
    "train",
]
