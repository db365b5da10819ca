"""The experiment configuration: defaults, files, ``--set`` overrides, validation.

A :class:`Config` has one dataclass per section (``env``, ``extractor``,
``extractors``, ``policy``, ``ppo``, ``train``, ``eval``, ``study``). Values come,
later winning, from: the defaults (SB3's PPO defaults for ``ppo``), a TOML or
YAML file (``--config FILE``), ``--set key=value`` overrides, and the dedicated
command-line flags (``--steps``, ``--scenario``, ``--seeds``...).

Every problem is a one-line :class:`~drivefx_core.errors.ConfigError` raised
before anything trains. ``docs/configuration.md`` lists every key.

One job: the schema. The sections' fields (name, default, type, range check), the
:class:`Config` built and validated from them, the checks that read several keys, the
loading order and what of a config a fingerprint covers are one declaration, read
together. What is not the schema lives beside it: text and files to nested dicts in
:mod:`drivefx_core.config_sources`, one value's conversion in
:mod:`drivefx_core.config_values`; the names other modules import from those
(``parse_value``, ``load_file``, ``check_device``...) stay importable from here.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivefx_core.allocator import DEFAULT_ALLOCATOR, check_allocator
from drivefx_core.config_sources import (  # noqa: F401  (parse_value: config's API as before)
    deep_merge,
    load_file,
    normalise_overrides,
    parse_sets,
    parse_value,
    set_dotted,
)
from drivefx_core.config_values import (  # noqa: F401  (check_device: config's API as before)
    as_dict,
    as_int,
    check_device,
    converter,
    require,
)
from drivefx_core.errors import ConfigError, did_you_mean
from drivefx_core.options import CONFIG_OPTIONS, DEFAULT_HEAD, OPTIONS

PAPER_EXTRACTORS: tuple[str, ...] = ("sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18")

# Training env i of trial seed s is seeded TRAIN_SEED_STRIDE * s + i; evaluation
# episode j uses eval.first_seed + j (>= EVAL_SEED_FLOOR): the two never overlap.
TRAIN_SEED_STRIDE = 1000
MAX_TRIAL_SEED = 999
# 10 billion steps: about 12 days at 10,000 steps/s; more is a typo, not an experiment
MAX_TRAIN_STEPS = 10**10
EVAL_SEED_FLOOR = 1_000_000


# -- sections ----------------------------------------------------------------
#
# Each key is written once: its dataclass field gives the name, the default and the type
# (from which the value's converter is derived, :data:`_CONVERTERS`), and its metadata the
# range check (:func:`_key`; :func:`_check_ranges` runs them), as options.py derives the
# extractor options from one table. Only the checks that read several keys are written out.


def _key(default: Any = dataclasses.MISSING, *, factory: Any = None, check: Any = None, rule: str = "",
         label: str | None = None, kind: str | None = None) -> Any:
    """A config field: ``check(value)`` must hold (``rule`` says what it means, ``label`` names
    the key in the message when it differs from ``section.key``; ``None`` is never checked);
    ``kind`` names its converter when the annotation does not (``"device"``)."""
    meta: dict[str, Any] = {}
    if check is not None:
        meta["check"] = (check, rule, label)
    if kind is not None:
        meta["kind"] = kind
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _positive(rule: str = ">= 1", label: str | None = None) -> dict[str, Any]:
    return {"check": lambda v: v >= 1, "rule": rule, "label": label}


def _non_negative(rule: str = ">= 0", label: str | None = None) -> dict[str, Any]:
    return {"check": lambda v: v >= 0, "rule": rule, "label": label}


def _above_zero(rule: str = "> 0") -> dict[str, Any]:
    return {"check": lambda v: v > 0, "rule": rule}


@dataclass
class EnvConfig:
    """The driving scenario and its options (passed to ``make_env``/``make_vec_env``)."""

    scenario: str = "paper"
    stack_size: int | None = _key(None, **_positive(">= 1 or null"))  # None: the scenario's default (1 grey frame)
    config: dict[str, Any] = field(default_factory=dict)  # highway-env config overrides


@dataclass
class ExtractorConfig:
    """Options given to every extractor (``policy_kwargs(name, **these)``)."""

    # the typed core options (drivefx_core.options); the speed options travel in ``options``
    features_dim: int = _key(OPTIONS["features_dim"].default, **_positive())
    pretrained: bool = OPTIONS["pretrained"].default
    weights: str | None = OPTIONS["weights"].default
    norm: str = OPTIONS["norm"].default
    resize: bool = OPTIONS["resize"].default
    options: dict[str, Any] = field(default_factory=dict)  # backbone options for all extractors


@dataclass
class PolicyConfig:
    """Policy/value heads, identical for every extractor."""

    pi: list[int] = field(default_factory=lambda: list(DEFAULT_HEAD))
    vf: list[int] = field(default_factory=lambda: list(DEFAULT_HEAD))
    #: initial log standard deviation of the Gaussian action noise (SB3's default 0.0:
    #: std 1 over the whole [-1, 1] steering range; rl-zoo3's CarRacing PPO uses -2)
    log_std_init: float = 0.0


@dataclass
class PPOConfig:
    """SB3 PPO keyword arguments; the defaults are SB3's own (checked by a test)."""

    learning_rate: float = _key(3e-4, **_above_zero())
    n_steps: int = _key(2048, **_positive())
    batch_size: int = _key(64, **_positive())  # >= 2 with normalize_advantage: _check_ranges
    n_epochs: int = _key(10, **_positive())
    gamma: float = _key(0.99, check=lambda v: 0 < v <= 1, rule="in (0, 1]")
    gae_lambda: float = _key(0.95, check=lambda v: 0 <= v <= 1, rule="in [0, 1]")
    clip_range: float = _key(0.2, **_above_zero())
    clip_range_vf: float | None = _key(None, **_above_zero("> 0 or null"))
    normalize_advantage: bool = True
    ent_coef: float = _key(0.0, **_non_negative())
    vf_coef: float = _key(0.5, **_non_negative())
    max_grad_norm: float = _key(0.5, **_above_zero())
    use_sde: bool = False
    sde_sample_freq: int = _key(-1, check=lambda v: v >= -1, rule=">= -1")
    target_kl: float | None = _key(None, **_above_zero("> 0 or null"))
    stats_window_size: int = _key(100, **_positive())
    device: str = _key("auto", kind="device")


@dataclass
class TrainConfig:
    steps: int = _key(100_000, check=lambda v: 1 <= v <= MAX_TRAIN_STEPS, label="train.steps (--steps)",
                      rule=f"a positive integer up to {MAX_TRAIN_STEPS:,}")
    n_envs: int = _key(1, check=lambda v: 1 <= v <= TRAIN_SEED_STRIDE, rule=f"in [1, {TRAIN_SEED_STRIDE}]")
    #: env steps between checkpoints; 0 = none
    checkpoint_freq: int = _key(10_000, **_non_negative(">= 0 (0 = no checkpoints)"))
    keep_checkpoints: int = _key(2, **_positive())
    progress: bool = True  # rich progress bar (only on a terminal)
    torch_threads: int = _key(0, **_non_negative(">= 0 (0 = torch default)"))  # 0 = torch's default
    allocator: str = DEFAULT_ALLOCATOR  # "keep": reuse freed memory (drivefx_core.allocator)
    #: n_envs > 1: "subproc" (a process per env) or "dummy" (in-process)
    vec_env: str = _key("subproc", check=lambda v: v in ("subproc", "dummy"), rule="'subproc' or 'dummy'")


@dataclass
class EvalConfig:
    episodes: int = _key(10, **_positive())  # final evaluation (the paper averages 10 races)
    #: env steps between periodic evaluations; 0 = none
    freq: int = _key(10_000, **_non_negative(">= 0 (0 = no periodic evaluation)"))
    periodic_episodes: int = _key(5, **_positive())
    first_seed: int = _key(EVAL_SEED_FLOOR, check=lambda v: v >= EVAL_SEED_FLOOR,
                           rule=f">= {EVAL_SEED_FLOOR} (training seeds stay below it)")
    deterministic: bool = True


@dataclass
class StudyConfig:
    extractors: list[str] = _key(factory=lambda: list(PAPER_EXTRACTORS), check=bool, rule="a non-empty list")
    seeds: int = _key(3, **_positive("a positive integer", "study.seeds (--seeds)"))
    first_seed: int = 0  # with seeds: the range check in _check_ranges
    pretrained: bool = False
    #: trials at once on this machine, each in its own process; 0 = cores // n_envs
    jobs: int = _key(1, **_non_negative(">= 0 (0 = auto: cores // train.n_envs)", "study.jobs (--jobs)"))


SECTIONS: dict[str, type] = {
    "env": EnvConfig,
    "extractor": ExtractorConfig,
    "policy": PolicyConfig,
    "ppo": PPOConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
    "study": StudyConfig,
}
ALL_SECTIONS = (*SECTIONS, "extractors")

# Keys that change nothing a trial computes: left out of fingerprints.
COSMETIC_KEYS = {
    # vec_env: same episodes either way (where envs run, not what they compute)
    "train": ("checkpoint_freq", "keep_checkpoints", "progress", "torch_threads", "allocator",
              "vec_env"),
}

# PPO keywords drivefx sets itself, with where the user sets them instead.
RESERVED_PPO = {
    "policy": "drivefx always uses 'CnnPolicy'",
    "env": "set the scenario with --scenario or env.scenario",
    "policy_kwargs": "set extractor.* / extractors.<name>.* and policy.pi / policy.vf",
    "seed": "use --seed / --seeds (study.first_seed)",
    "tensorboard_log": "logs always go to the trial folder",
    "verbose": "drivefx logs to progress.csv and TensorBoard",
    "rollout_buffer_class": "not configurable from a file",
    "rollout_buffer_kwargs": "not configurable from a file",
    "_init_setup_model": "internal to SB3",
}


def ppo_signature() -> dict[str, inspect.Parameter]:
    """The keyword parameters of the installed ``PPO.__init__``."""
    from stable_baselines3 import PPO

    return {k: v for k, v in inspect.signature(PPO.__init__).parameters.items() if k != "self"}


# -- range checks ------------------------------------------------------------


#: section -> key -> converter, derived from the dataclasses (one schema)
_CONVERTERS: dict[str, dict[str, Any]] = {
    name: {f.name: converter(f) for f in dataclasses.fields(klass)} for name, klass in SECTIONS.items()
}


def _check_ranges(c: Config) -> None:
    """Every field's own check (its metadata), then the checks that read several keys."""
    for name in SECTIONS:
        section = getattr(c, name)
        for f in dataclasses.fields(section):
            rule = f.metadata.get("check")
            v = getattr(section, f.name)
            if rule is not None and (v is not None or not str(f.type).replace(" ", "").endswith("|None")):
                check, text, label = rule
                require(bool(check(v)), label or f"{name}.{f.name}", text, v)
    p, t, s = c.ppo, c.train, c.study
    if p.normalize_advantage:
        require(
            p.batch_size >= 2, "ppo.batch_size", ">= 2 when ppo.normalize_advantage is true (SB3)",
            p.batch_size,
        )
    check_allocator(t.allocator)
    last = s.first_seed + s.seeds - 1
    if not (0 <= s.first_seed and last <= MAX_TRIAL_SEED):
        raise ConfigError(
            f"the study's seeds must lie in [0, {MAX_TRIAL_SEED}]: study.first_seed={s.first_seed} with "
            f"study.seeds={s.seeds} (--seeds) gives seeds {s.first_seed}..{last}; lower one of them."
        )


def check_trial_seed(seed: int) -> int:
    """A trial seed in ``[0, 999]`` (training env seeds are ``1000 * seed + i``)."""
    seed = as_int("seed (--seed)", seed)
    require(0 <= seed <= MAX_TRIAL_SEED, "seed (--seed)", f"in [0, {MAX_TRIAL_SEED}]", seed)
    return seed


# -- the model ---------------------------------------------------------------


@dataclass
class Config:
    """The whole configuration of a trial or a study (see ``docs/configuration.md``)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    extractor: ExtractorConfig = field(default_factory=ExtractorConfig)
    extractors: dict[str, dict[str, Any]] = field(default_factory=dict)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    study: StudyConfig = field(default_factory=StudyConfig)

    # -- (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None, *, source: str = "config") -> Config:
        """Build and validate a config from nested dicts (unset keys keep their defaults)."""
        data = dict(data or {})
        unknown = [k for k in data if k not in ALL_SECTIONS]
        if unknown:
            k = unknown[0]
            raise ConfigError(
                f"{source}: unknown section {k!r}.{did_you_mean(k, ALL_SECTIONS)} "
                f"Sections: {', '.join(ALL_SECTIONS)}."
            )
        kwargs: dict[str, Any] = {}
        for name, klass in SECTIONS.items():
            raw = data.get(name, {})
            if raw is None:
                raw = {}
            if not isinstance(raw, Mapping):
                raise ConfigError(f"{source}: section {name!r} must be a table of keys, got {raw!r}.")
            kwargs[name] = _build_section(name, klass, dict(raw), source)
        ext = data.get("extractors", {}) or {}
        if not isinstance(ext, Mapping):
            raise ConfigError(f"{source}: section 'extractors' must map extractor names to options.")
        per: dict[str, dict[str, Any]] = {}
        for ename, opts in ext.items():
            if not isinstance(opts, Mapping):
                raise ConfigError(
                    f"{source}: extractors.{ename} must be a table of options, got {opts!r}."
                )
            per[str(ename)] = _extractor_options(f"extractors.{ename}", dict(opts))
        cfg = cls(extractors=per, **kwargs)
        _check_ranges(cfg)
        return cfg

    def merged(self, overrides: Mapping[str, Any] | None, *, source: str = "--set") -> Config:
        """A new config with nested ``overrides`` applied (validated)."""
        if not overrides:
            return self.from_dict(self.to_dict())
        return self.from_dict(deep_merge(self.to_dict(), overrides), source=source)

    # -- what PPO and the extractor get
    def ppo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``PPO(...)``, checked against the installed signature."""
        sig = ppo_signature()
        out = {}
        defaults = PPOConfig()
        for f in dataclasses.fields(PPOConfig):
            value = getattr(self.ppo, f.name)
            if f.name not in sig:
                if value == getattr(defaults, f.name):
                    continue  # an older/newer SB3 without this keyword; default is harmless
                raise ConfigError(
                    f"ppo.{f.name} is not a keyword of the installed stable-baselines3 PPO; remove it."
                )
            out[f.name] = value
        return out

    def extractor_kwargs(self, name: str, *, pretrained: bool | None = None) -> dict[str, Any]:
        """Keyword arguments for ``policy_kwargs(name, **these)`` (net_arch included)."""
        e = self.extractor
        kw: dict[str, Any] = {"features_dim": e.features_dim}
        if e.norm != OPTIONS["norm"].default:
            kw["norm"] = e.norm
        if e.resize:
            kw["resize"] = True
        if e.pretrained:
            kw["pretrained"] = True
        if e.weights is not None:
            kw["weights"] = e.weights
        kw.update(e.options)
        kw.update(self.extractors.get(name, {}))
        if pretrained is not None:
            kw["pretrained"] = pretrained
            if not pretrained:
                kw.pop("weights", None)
        if not kw.get("pretrained"):
            kw.pop("pretrained", None)
        return kw

    def net_arch(self) -> dict[str, list[int]]:
        return {"pi": list(self.policy.pi), "vf": list(self.policy.vf)}


_EXTRACTOR_CORE = CONFIG_OPTIONS


def _extractor_options(prefix: str, raw: dict[str, Any]) -> dict[str, Any]:
    """Per-extractor options: core keys are type-checked, the rest go to the backbone."""
    out: dict[str, Any] = {}
    conv = _CONVERTERS["extractor"]
    for k, v in raw.items():
        if k == "options":
            out.update(as_dict(f"{prefix}.options", v))
        elif k in _EXTRACTOR_CORE:
            out[k] = conv[k](f"{prefix}.{k}", v)
        else:
            out[k] = v
    return out


def _build_section(name: str, klass: type, raw: dict[str, Any], source: str) -> Any:
    names = [f.name for f in dataclasses.fields(klass)]
    conv = _CONVERTERS[name]
    values: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for k, v in raw.items():
        if k in conv:
            values[k] = conv[k](f"{name}.{k}", v)
        elif name == "extractor":
            extra[k] = v  # a backbone option, checked against the extractor's spec later
        elif name == "ppo":
            raise ConfigError(f"{source}: {_ppo_key_message(k)}")
        else:
            raise ConfigError(
                f"{source}: unknown key {name}.{k}.{did_you_mean(k, names)} "
                f"Keys of [{name}]: {', '.join(names)}."
            )
    if extra:
        values["options"] = {**values.get("options", {}), **extra}
    return klass(**values)


def _ppo_key_message(k: str) -> str:
    sig = ppo_signature()
    if k in RESERVED_PPO:
        return f"ppo.{k} cannot be set: {RESERVED_PPO[k]}."
    if k in sig:
        return f"ppo.{k} is a PPO keyword drivefx does not expose."
    choices = [f.name for f in dataclasses.fields(PPOConfig)]
    return (
        f"ppo.{k} is not a keyword of stable-baselines3 PPO.{did_you_mean(k, choices)} "
        f"Accepted: {', '.join(choices)}."
    )


# -- loading -----------------------------------------------------------------


def load_config(
    path: str | os.PathLike | None = None,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> Config:
    """Defaults < file < ``overrides`` (Python) < ``sets`` (``--set``) < ``flags`` (CLI options).

    ``flags`` maps dotted keys to values (``{"train.steps": 1000}``); ``None`` values are ignored.
    """
    data: dict[str, Any] = {}
    if path is not None:
        data = deep_merge(data, load_file(path))
        Config.from_dict(data, source=f"config file {str(path)!r}")  # blame the file first
    if overrides:
        data = deep_merge(data, normalise_overrides(overrides))
        Config.from_dict(data, source="overrides")
    if sets:
        data = deep_merge(data, parse_sets(sets))
        Config.from_dict(data, source="--set")
    if flags:
        nested: dict[str, Any] = {}
        for key, value in flags.items():
            if value is not None:
                set_dotted(nested, key.split("."), value)
        data = deep_merge(data, nested)
    return Config.from_dict(data, source="options")


def load_files(paths: Sequence[str | os.PathLike]) -> dict[str, Any]:
    """Config files merged in the order given (``--config base.toml --config fast.toml``).

    A later file's keys replace an earlier one's; tables merge key by key, as ``--set``
    merges over a file. Each file is checked as it is merged, so an error names it.
    """
    data: dict[str, Any] = {}
    for path in paths:
        data = deep_merge(data, load_file(path))
        Config.from_dict(data, source=f"config file {str(path)!r}")
    return data


def resolve_rollout(config: Config) -> tuple[Config, list[str]]:
    """Shrink ``ppo.n_steps``/``ppo.batch_size`` so one rollout is not larger than the run.

    Returns the resolved config (what trials save and fingerprint) and the notices to print.
    """
    c = Config.from_dict(config.to_dict())
    notices: list[str] = []
    steps, n_envs = c.train.steps, c.train.n_envs
    rollout = c.ppo.n_steps * n_envs
    if steps < rollout:
        n_steps = max(-(-steps // n_envs), 2 if n_envs == 1 else 1)  # integer ceil: no float rounding
        notices.append(
            f"ppo.n_steps reduced from {c.ppo.n_steps} to {n_steps}: {steps} steps is less than one "
            f"rollout of {c.ppo.n_steps} x {n_envs} env(s)."
        )
        c.ppo.n_steps = n_steps
        rollout = n_steps * n_envs
    if c.ppo.batch_size > rollout:
        notices.append(
            f"ppo.batch_size reduced from {c.ppo.batch_size} to {rollout}: a rollout holds only "
            f"{c.ppo.n_steps} x {n_envs} = {rollout} steps."
        )
        c.ppo.batch_size = rollout
    if steps % rollout:
        total = -(-steps // rollout) * rollout
        notices.append(
            f"PPO trains whole rollouts: train.steps={steps:,} becomes {total:,} steps "
            f"({total // rollout:,} rollouts of {rollout:,})."
        )
    return c, notices


def fingerprint_settings(config: Config) -> dict[str, Any]:
    """The part of a config that determines results (no study lists, no cosmetic keys)."""
    d = config.to_dict()
    d.pop("study", None)
    d.pop("extractors", None)  # recorded per trial, in extractor_kwargs
    d.pop("extractor", None)
    for section, keys in COSMETIC_KEYS.items():
        for k in keys:
            d[section].pop(k, None)
    return d
