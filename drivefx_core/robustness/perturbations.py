"""The perturbation suite: what each perturbation does, exactly, at levels 0-3.

Level 0 is the unperturbed evaluation (observation transforms at level 0 are exact
identities, render and traffic ones change no config key); levels 1, 2 and 3 are
increasingly strong (docs/robustness.md has the table). Three kinds:

* **observation** perturbations change the image the policy receives, after the
  env drew it: Gaussian pixel noise, a brightness/contrast shift, occluding
  patches and an observation delay (:class:`PerturbedObservation`, a gymnasium
  ``ObservationWrapper``);
* **render** perturbations change how the env draws it: the colour-to-grey
  weights and the zoom (``GrayscaleObservation`` ``weights`` and ``scaling``,
  env config);
* **traffic** perturbations change the simulation through env config keys of
  the ``paper`` scenario: the number of opponents, their speeds, the ego's speed.

Every random draw comes from ``numpy.random.default_rng([episode_seed, salt])``
(``salt`` fixed per perturbation), re-seeded at each ``reset(seed=...)``: an
episode's perturbation depends only on its seed, so results are reproducible
and independent of episode order. The draws do not depend on the level (noise
is the same standard normal field scaled by the level's std; occluders are the
first ``n`` of the same four patches), so the levels of one episode are nested.
"""

from __future__ import annotations

import copy
import zlib
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from drivefx_core.errors import ConfigError, did_you_mean
from drivefx_core.scenarios import get_scenario
from drivefx_core.scenarios.rendering import GREY_WEIGHTS

LEVELS = (0, 1, 2, 3)

#: highway-env's own grey weights (ego and opponents 177 vs 176: indistinguishable).
STOCK_GREY_WEIGHTS = (0.2989, 0.587, 0.114)
#: grey value of the occluding patches: no rendered frame holds it (outlines are 60).
OCCLUDER_GREY = 0
#: occluding patch side, as a fraction of the frame's shorter side (30 px at 150 px).
OCCLUDER_SIDE = 0.2
MAX_OCCLUDERS = 4


@dataclass(frozen=True)
class Perturbation:
    """One perturbation: its name, kind, and the parameter of each level (index = level)."""

    name: str
    kind: str  # "observation" (image after drawing), "render" (how the env draws), "traffic"
    summary: str
    parameter: str  # what the level's value is
    values: tuple[Any, ...]  # values[level], level 0 = unperturbed
    scenarios: tuple[str, ...] | None = None  # scenarios it is defined for (None: all)

    def value(self, level: int) -> Any:
        return self.values[level]

    def describe(self, level: int) -> str:
        return f"{self.parameter} = {_fmt(self.values[level])}"


def _fmt(v: Any) -> str:
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _grey_mix(t: float) -> tuple[float, float, float]:
    """drivefx's weights moved a fraction ``t`` towards highway-env's (``t = 0`` is exact)."""
    if t == 0:
        return tuple(float(w) for w in GREY_WEIGHTS)  # type: ignore[return-value]
    return tuple(round((1 - t) * a + t * b, 6) for a, b in zip(GREY_WEIGHTS, STOCK_GREY_WEIGHTS, strict=True))  # type: ignore[return-value]


PERTURBATIONS: dict[str, Perturbation] = {
    p.name: p
    for p in [
        Perturbation("noise", "observation", "Gaussian pixel noise, clipped to [0, 255] and rounded",
                     "std (grey levels)", (0.0, 8.0, 16.0, 32.0)),
        Perturbation("brightness", "observation",
                     "brightness/contrast shift: clip(contrast * (x - 128) + 128 + offset)",
                     "(offset, contrast)", ((0.0, 1.0), (20.0, 0.8), (40.0, 0.6), (60.0, 0.4))),
        Perturbation("grey_weights", "render",
                     "colour-to-grey weights moved towards highway-env's (ego/opponent contrast shrinks)",
                     "RGB weights", tuple(_grey_mix(t) for t in (0.0, 1 / 3, 2 / 3, 1.0))),
        Perturbation("occlusion", "observation",
                     f"black square patches ({int(OCCLUDER_SIDE * 100)}% of the frame side) at "
                     "uniform random positions, new each step",
                     "patches", (0, 1, 2, 4)),
        Perturbation("zoom", "render", "zoom out: the renderer's scaling (px per m) times a factor",
                     "scaling factor", (1.0, 0.8, 0.6, 0.4)),
        Perturbation("delay", "observation",
                     "observation delay: the policy sees the observation of k steps ago",
                     "k (steps)", (0, 1, 2, 3)),
        Perturbation("opponents", "traffic", "more opponents than training (1-5)",
                     "opponents", (None, 6, 8, 10), scenarios=("paper",)),
        Perturbation("slow_opponents", "traffic", "slower opponents (training: uniform 6-9 m/s)",
                     "initial speed range (m/s)", (None, (5.0, 8.0), (4.0, 7.0), (3.0, 6.0)),
                     scenarios=("paper",)),
        Perturbation("fast_opponents", "traffic",
                     "faster opponents, up to the track's 10 m/s limit that IDM traffic obeys",
                     "initial speed range (m/s)", (None, (7.0, 10.0), (8.0, 10.0), (9.0, 10.0)),
                     scenarios=("paper",)),
        Perturbation("ego_speed", "traffic", "a faster ego (training: 10 m/s, steering only)",
                     "ego speed (m/s)", (None, 12.0, 14.0, 16.0), scenarios=("paper",)),
    ]
}


def get_perturbation(name: str) -> Perturbation:
    if name in PERTURBATIONS:
        return PERTURBATIONS[name]
    raise ConfigError(
        f"Unknown perturbation {name!r}: known are {', '.join(PERTURBATIONS)}; pass KIND=LEVEL, "
        f"e.g. --perturb noise=2.{did_you_mean(str(name), PERTURBATIONS)}"
    )


def parse_perturb(text: str) -> tuple[str, int]:
    """``"noise=2"`` -> ``("noise", 2)``; a one-line ``ConfigError`` for anything else."""
    name, sep, level = str(text).partition("=")
    name = name.strip()
    get_perturbation(name)
    if not sep:
        raise ConfigError(f"--perturb {text!r} has no level: pass {name}=LEVEL with LEVEL in 0..3.")
    try:
        lv = int(level)
    except ValueError:
        lv = -1
    if lv not in LEVELS:
        raise ConfigError(f"--perturb {text!r}: the level must be one of 0, 1, 2, 3, got {level!r}.")
    return name, lv


def check_supported(name: str, scenario: str) -> None:
    """Refuse a perturbation not defined for ``scenario`` (the traffic ones are paper-only)."""
    p = get_perturbation(name)
    if p.scenarios is not None and scenario not in p.scenarios:
        raise ConfigError(
            f"perturbation {name!r} is defined for scenario(s) {', '.join(p.scenarios)} only, not "
            f"{scenario!r} (it sets that scenario's traffic); drop it or evaluate on {p.scenarios[0]}."
        )


# -- env config changes -------------------------------------------------------------------


def env_config(perturbations: Sequence[tuple[str, int]], scenario: str,
               base: Mapping[str, Any] | None) -> dict[str, Any]:
    """The env ``config`` option: ``base`` (the trial's overrides) with the perturbations' changes.

    Level 0 changes nothing. ``zoom`` multiplies the scaling in effect (the trial's
    override, else the scenario's).
    """
    cfg = copy.deepcopy(dict(base or {}))
    obs = dict(cfg.get("observation") or {})
    for name, level in perturbations:
        check_supported(name, scenario)
        p = get_perturbation(name)
        v = p.value(level)
        if level == 0 or p.kind == "observation":
            continue
        if name == "grey_weights":
            obs["weights"] = list(v)
        elif name == "zoom":
            scaling = obs.get("scaling", get_scenario(scenario).config["observation"]["scaling"])
            obs["scaling"] = float(scaling) * float(v)
        elif name == "opponents":
            cfg["opponents_range"] = [int(v), int(v)]
        elif name in ("slow_opponents", "fast_opponents"):
            cfg["opponent_speed_range"] = [float(v[0]), float(v[1])]
        elif name == "ego_speed":
            cfg["ego_speed"] = float(v)
    if obs:
        cfg["observation"] = obs
    return cfg


# -- observation transforms ---------------------------------------------------------------


def _salt(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


class ObservationTransform:
    """One observation perturbation; ``start`` at every reset, ``__call__`` on every observation."""

    name = ""

    def __init__(self, value: Any) -> None:
        self.value = value
        self.rng = np.random.default_rng(_salt(self.name))

    def start(self, seed: int | None) -> None:
        # seeded from the episode seed; a reset without a seed continues the stream
        if seed is not None:
            self.rng = np.random.default_rng([int(seed), _salt(self.name)])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class GaussianNoise(ObservationTransform):
    """``clip(rint(x + std * N(0, 1)), 0, 255)``, independently per pixel and step."""

    name = "noise"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        z = self.rng.standard_normal(obs.shape)
        return np.clip(np.rint(obs + float(self.value) * z), 0, 255).astype(np.uint8)


class BrightnessContrast(ObservationTransform):
    """``clip(rint(contrast * (x - 128) + 128 + offset), 0, 255)`` (no randomness)."""

    name = "brightness"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        offset, contrast = (float(v) for v in self.value)
        out = contrast * (obs.astype(np.float64) - 128.0) + 128.0 + offset
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def occluder_side(shape: Sequence[int]) -> int:
    """Side in px of an occluding patch on frames of ``shape`` (..., H, W)."""
    return max(1, int(round(OCCLUDER_SIDE * min(shape[-2], shape[-1]))))


class Occlusion(ObservationTransform):
    """``n`` square patches of grey 0 at uniform positions, drawn anew every step.

    Positions of :data:`MAX_OCCLUDERS` patches are drawn each step whatever ``n``,
    and the first ``n`` used, so level 2's patches include level 1's.
    """

    name = "occlusion"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h, w = obs.shape[-2], obs.shape[-1]
        side = occluder_side(obs.shape)
        rows = self.rng.integers(0, h - side + 1, size=MAX_OCCLUDERS)
        cols = self.rng.integers(0, w - side + 1, size=MAX_OCCLUDERS)
        out = obs.copy()
        for r, c in list(zip(rows, cols, strict=True))[: int(self.value)]:
            out[..., r:r + side, c:c + side] = OCCLUDER_GREY
        return out


class Delay(ObservationTransform):
    """The observation of ``k`` steps ago; right after a reset, the reset observation."""

    name = "delay"

    def start(self, seed: int | None) -> None:
        super().start(seed)
        self.queue: deque[np.ndarray] = deque(maxlen=int(self.value) + 1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if not self.queue:  # the reset observation: nothing older exists
            self.queue.extend([obs] * (int(self.value) + 1))
        else:
            self.queue.append(obs)
        return self.queue[0]


TRANSFORMS: dict[str, type[ObservationTransform]] = {
    c.name: c for c in (GaussianNoise, BrightnessContrast, Occlusion, Delay)
}


class PerturbedObservation(gymnasium.ObservationWrapper):
    """Applies observation perturbations, in the given order, to every observation.

    ``reset(seed=s)`` re-seeds each one from ``s`` (see the module docstring).
    """

    def __init__(self, env: gymnasium.Env, perturbations: Sequence[tuple[str, int]]) -> None:
        super().__init__(env)
        self.transforms = [TRANSFORMS[n](get_perturbation(n).value(lv)) for n, lv in perturbations]
        for t in self.transforms:
            t.start(None)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        for t in self.transforms:
            t.start(seed)
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        for t in self.transforms:
            observation = t(observation)
        return observation


def wrap(env: gymnasium.Env, perturbations: Sequence[tuple[str, int]]) -> gymnasium.Env:
    """``env`` with the observation perturbations of ``perturbations`` (level 0 ones included:
    they are exact identities), or ``env`` itself when there are none."""
    obs = [(n, lv) for n, lv in perturbations if get_perturbation(n).kind == "observation"]
    return PerturbedObservation(env, obs) if obs else env


def table() -> list[dict[str, Any]]:
    """Every perturbation with its parameter per level (docs, ``--json``)."""
    return [
        {"name": p.name, "kind": p.kind, "summary": p.summary, "parameter": p.parameter,
         "levels": {str(lv): p.values[lv] for lv in LEVELS}, "scenarios": p.scenarios}
        for p in PERTURBATIONS.values()
    ]


__all__ = [
    "LEVELS",
    "PERTURBATIONS",
    "Perturbation",
    "PerturbedObservation",
    "check_supported",
    "env_config",
    "get_perturbation",
    "occluder_side",
    "parse_perturb",
    "table",
    "wrap",
]
