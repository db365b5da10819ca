"""Planning: validate everything and list the trials of a study (or of one ``drivefx train``)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from drivefx_core.config import (
    Config,
    check_device,
    check_trial_seed,
    resolve_rollout,
)
from drivefx_core.errors import (
    ConfigError,
    DrivefxError,
    did_you_mean,
)
from drivefx_core.evaluation import observation_space
from drivefx_core.numbers import check_positive_int
from drivefx_core.provenance import (
    command_line,
    read_json,
)
from drivefx_core.registry import get_registry
from drivefx_core.scenarios import get_scenario
from drivefx_core.speed import resolve_auto_options
from drivefx_core.study.cost import arm_cost
from drivefx_core.study.folders import (
    check_out_arg,
    check_out_dir,
    check_out_early,
    default_study_dir,
)
from drivefx_core.study.record import Arm, StudyPlan, recorded_costs, recorded_speed_decisions
from drivefx_core.study.resume import check_existing_study
from drivefx_core.study.settings import ConfigSource, build_config, study_settings
from drivefx_core.study.validate import (
    _check_option_names,
    check_arm_signal,
    check_memory,
    validate_extractor,
    with_norm,
)
from drivefx_core.trial import (
    TrialSpec,
    arm_folder,
    arm_label,
    check_trial_folder,
    make_trial_spec,
)
from drivefx_core.trialfolder import CONFIG_FILE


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
    allow_blind: Sequence[str] = (),
) -> StudyPlan:
    """Validate everything and list the trials; nothing trains. Raises ``DrivefxError``.

    Every arm must pass the signal check (it sees distinct frames and its layers get
    gradient, :mod:`drivefx_core.signalcheck`) unless ``allow_blind`` names it.
    """
    check_out_arg(out)
    check_positive_int(steps, "--steps", none=True)
    check_positive_int(seeds, "--seeds", none=True)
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
                spec = registry.get(n)
            except DrivefxError:
                raise ConfigError(
                    f"extractors.{n}: unknown extractor {n!r}.{did_you_mean(n, registry.names())}"
                ) from None
            # not in this run, so never built: its option names are checked now (T24), not
            # when it joins a later run (its values need a build, and are checked then)
            _check_option_names(spec.name, cfg.extractors[n])
    obs_space = observation_space(cfg)
    check_memory(cfg, obs_space, trials=len(names) * cfg.study.seeds)
    if out is None:
        out = default_study_dir(cfg)
    out_p = Path(out).expanduser()
    check_out_early(out_p)  # before any extractor is built (O02: was 14 s for a wrong --out)
    recorded = recorded_speed_decisions(out_p)
    costs = recorded_costs(out_p)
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
        kwargs = with_norm(kwargs, validate_extractor(name, kwargs, cfg, obs_space))
        pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
        label = arm_label(name, pre)
        kwargs, decision = _concrete_speed(name, label, kwargs, cfg, obs_space, recorded.get(label), out_p)
        signal = check_arm_signal(name, label, kwargs, cfg, allow_blind)
        cost = costs.get(label) or arm_cost(name, obs_space, kwargs, cfg.train.torch_threads)
        arms.append(Arm(label, name, pre, arm_folder(name, pre), decision, signal, cost))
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
    check_existing_study(plan)
    check_out_dir(out_p)
    return plan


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
    check_positive_int(steps, "--steps", none=True)
    seed = check_trial_seed(0 if seed is None else seed)
    cfg = build_config(config, sets=sets, overrides=overrides,
                       flags={"train.steps": steps, "env.scenario": scenario})

    cfg.env.scenario = get_scenario(cfg.env.scenario).name
    check_device(cfg.ppo.device)  # trains here: a missing GPU is an error, not a CPU run
    cfg, notices = resolve_rollout(cfg)
    name = get_registry().get(extractor).name
    kwargs = cfg.extractor_kwargs(name)
    obs_space = observation_space(cfg)
    check_memory(cfg, obs_space)
    kwargs = with_norm(kwargs, validate_extractor(name, kwargs, cfg, obs_space))
    pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
    if out is None:
        out = Path("runs") / f"{arm_folder(name, pre)}_seed{seed}"
    out = Path(out).expanduser()
    old = read_json(out / CONFIG_FILE) if out.is_dir() else None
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
