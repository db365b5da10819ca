"""The experiment configuration: defaults, files, ``--set`` overrides, validation.

A :class:`Config` has one dataclass per section (``env``, ``extractor``,
``extractors``, ``policy``, ``ppo``, ``train``, ``eval``, ``study``). Values come,
later winning, from: the defaults (SB3's PPO defaults for ``ppo``), a TOML or
YAML file (``--config FILE``), ``--set key=value`` overrides, and the dedicated
command-line flags (``--steps``, ``--scenario``, ``--seeds``...).

Every problem is a one-line :class:`~drivefx_core.errors.ConfigError` raised
before anything trains. ``docs/configuration.md`` lists every key.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from drivefx_core.allocator import DEFAULT_ALLOCATOR, check_allocator
from drivefx_core.errors import ConfigError, did_you_mean, first_line
from drivefx_core.options import CONFIG_OPTIONS, DEFAULT_HEAD, OPTIONS

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, as a package
    import tomli as tomllib  # type: ignore[no-redef]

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


# -- value parsing ------------------------------------------------------------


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


# -- type and range checks ---------------------------------------------------


def _type_name(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def _as_int(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
            return int(v)
        raise ConfigError(f"{key} must be an integer, got {v!r} ({_type_name(v)}).")
    return v


def _as_float(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key} must be a number, got {v!r} ({_type_name(v)}).")
    f = float(v)
    if not math.isfinite(f):
        raise ConfigError(f"{key} must be finite, got {v!r}.")
    return f


def _as_bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{key} must be true or false, got {v!r} ({_type_name(v)}).")
    return v


def _as_str(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{key} must be a non-empty string, got {v!r} ({_type_name(v)}).")
    return v


def _as_int_list(key: str, v: Any, *, allow_empty: bool = True) -> list[int]:
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, (list, tuple)):
        raise ConfigError(f"{key} must be a list of integers such as [64, 64], got {v!r}.")
    out = [_as_int(f"{key}[{i}]", x) for i, x in enumerate(v)]
    if not allow_empty and not out:
        raise ConfigError(f"{key} must not be empty.")
    if any(x < 1 for x in out):
        raise ConfigError(f"{key} must hold positive layer sizes, got {v!r}.")
    return out


def _as_dict(key: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{key} must be a table of keys, got {v!r} ({_type_name(v)}).")
    return dict(v)


def _as_str_list(key: str, v: Any) -> list[str]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) and x for x in v):
        raise ConfigError(f"{key} must be a list of extractor names, got {v!r}.")
    return list(v)


def _opt(conv):
    def inner(key: str, v: Any):
        return None if v is None else conv(key, v)

    return inner


def _check(cond: bool, key: str, rule: str, v: Any) -> None:
    if not cond:
        raise ConfigError(f"{key} must be {rule}, got {v!r}.")


def check_device(device: str, what: str = "ppo.device") -> None:
    """Refuse a CUDA device this machine does not have (SB3 would train on the CPU silently).

    Called where the trial runs and at planning for local runs; not in :meth:`Config.from_dict`,
    so a trial trained on a GPU can still be read and evaluated on a CPU machine.
    """
    if device in (None, "auto"):
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}.") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(
                f"{what}={device!r} but torch sees no CUDA GPU on this machine (SB3 would train on "
                "the CPU and record 'cuda'); use 'auto' or 'cpu'."
            )
        if dev.index is not None and dev.index >= count:
            raise ConfigError(f"{what}={device!r} but this machine has {count} CUDA GPU(s) (cuda:0..{count - 1}).")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}.")


def _device(key: str, v: Any) -> str:
    v = _as_str(key, v)
    if v == "auto":
        return v
    import torch

    try:
        torch.device(v)
    except (RuntimeError, ValueError):
        raise ConfigError(f"{key} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {v!r}.") from None
    return v


#: converters by the annotation of a field (``X | None``: ``None`` or an X), or by its ``kind``
_BY_TYPE: dict[str, Any] = {
    "int": _as_int, "float": _as_float, "bool": _as_bool, "str": _as_str, "list[int]": _as_int_list,
    "list[str]": _as_str_list, "dict[str,Any]": _as_dict, "device": _device,
}


def _converter(f: dataclasses.Field) -> Any:
    kind = f.metadata.get("kind") or str(f.type).replace(" ", "")
    if kind.endswith("|None"):
        return _opt(_BY_TYPE[kind[: -len("|None")]])
    return _BY_TYPE[kind]


#: section -> key -> converter, derived from the dataclasses (one schema)
_CONVERTERS: dict[str, dict[str, Any]] = {
    name: {f.name: _converter(f) for f in dataclasses.fields(klass)} for name, klass in SECTIONS.items()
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
                _check(bool(check(v)), label or f"{name}.{f.name}", text, v)
    p, t, s = c.ppo, c.train, c.study
    if p.normalize_advantage:
        _check(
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
    seed = _as_int("seed (--seed)", seed)
    _check(0 <= seed <= MAX_TRIAL_SEED, "seed (--seed)", f"in [0, {MAX_TRIAL_SEED}]", seed)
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
            out.update(_as_dict(f"{prefix}.options", v))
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
