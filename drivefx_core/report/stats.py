"""Aggregate scores with stratified-bootstrap confidence intervals (rliable).

What is computed (docs/reports.md says the same):

* **Per-seed score.** For each trial (arm, seed) that finished: the mean over its
  final evaluation episodes (``evaluation.json`` ``per_episode``: deterministic
  actions, fixed evaluation seeds) of the episode return, and of the survival
  time in seconds (``steps / policy_frequency``). One number per seed and metric.
* **Aggregates per arm** over its per-seed scores, as a ``(seeds x 1 task)``
  matrix: mean (:func:`rliable.metrics.aggregate_mean`), median over seeds
  (``numpy.median``: rliable's ``aggregate_median`` is the median over tasks of the
  per-task means, i.e. the mean again with one task) and interquartile mean (IQM,
  the 25% trimmed mean of :func:`rliable.metrics.aggregate_iqm`), with 95% percentile confidence intervals
  from :func:`rliable.library.get_interval_estimates` (a stratified bootstrap over
  seeds; one scenario is one task). With one seed there is no interval.
* **Probability of improvement** ``P(X > Y)``: :func:`rliable.metrics.probability_of_improvement`
  (the Mann-Whitney U statistic over seed pairs, ties counting 1/2, divided by
  ``n_X * n_Y``) with a 95% CI from the stratified independent bootstrap of
  ``get_interval_estimates``. ``P(Y > X) = 1 - P(X > Y)`` exactly, so each pair is
  bootstrapped once and the reverse is its complement.
* The reported values come from rliable's functions. Inside the bootstrap, numpy
  re-implementations of the same functions are used (rliable's call scipy, about
  1 ms per resample), after checking on the data that they give rliable's values;
  the resamples themselves are rliable's (``StratifiedBootstrap`` from arch).
* Resamples: ``reps`` (default :data:`DEFAULT_REPS`), drawn from numpy's global
  generator seeded with ``seed`` (default 0; rliable draws from it, whatever its
  ``random_state``): the same study gives the same intervals.
"""

from __future__ import annotations

import functools
import math
import statistics
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivefx_core.report.data import ArmData

DEFAULT_REPS = 2000
CONFIDENCE = 0.95
METRICS = {
    "return": ("episode_return", "episode return"),
    "survival_s": ("survival_s", "survival time (s)"),
}
STATISTICS = ("mean", "median", "iqm")


@functools.lru_cache(maxsize=1)
def rliable_modules() -> tuple[Any, Any]:
    """``(rliable.library, rliable.metrics)``, imported on first use (they pull in scipy and arch).

    rliable needs ``arch<8``, which does not import under pandas 3: pyproject pins ``pandas<3``.
    """
    from rliable import library, metrics

    return library, metrics


# -- per-seed scores ---------------------------------------------------------------------


def per_seed_scores(arm: ArmData) -> dict[str, dict[int, float]]:
    """metric -> {seed: mean over that seed's evaluation episodes} for the finished trials."""
    out: dict[str, dict[int, float]] = {m: {} for m in METRICS}
    for t in arm.done:
        eps = t.episodes
        for metric, (key, _) in METRICS.items():
            vals = [float(e[key]) for e in eps if e.get(key) is not None]
            if vals:
                out[metric][t.seed] = float(statistics.fmean(vals))
    return out


# -- aggregates ---------------------------------------------------------------------------


@dataclass
class Estimate:
    value: float
    ci: tuple[float, float] | None

    def to_dict(self) -> dict[str, Any]:
        return {"value": _clean(self.value), "ci95": None if self.ci is None else [_clean(c) for c in self.ci]}


@dataclass
class ArmStats:
    label: str
    n_seeds: int
    per_seed: dict[int, float]
    estimates: dict[str, Estimate] = field(default_factory=dict)  # mean | median | iqm

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_seeds": self.n_seeds,
            "per_seed": {str(k): _clean(v) for k, v in sorted(self.per_seed.items())},
            **{k: e.to_dict() for k, e in self.estimates.items()},
        }


@dataclass
class Improvement:
    x: str
    y: str
    value: float
    ci: tuple[float, float] | None

    def to_dict(self) -> dict[str, Any]:
        return {"x": self.x, "y": self.y, "p_x_better": _clean(self.value),
                "ci95": None if self.ci is None else [_clean(c) for c in self.ci]}


@dataclass
class MetricStats:
    metric: str
    arms: dict[str, ArmStats]
    improvement: list[Improvement]
    overlaps: dict[str, list[tuple[str, str]]]  # statistic -> arm pairs whose CIs overlap

    def to_dict(self) -> dict[str, Any]:
        return {
            "arms": {k: a.to_dict() for k, a in self.arms.items()},
            "probability_of_improvement": [i.to_dict() for i in self.improvement],
            "ci_overlaps": {k: [list(p) for p in v] for k, v in self.overlaps.items()},
        }


def _clean(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _interval_estimates(library: Any, scores: Mapping[str, Any], func: Any, reps: int, seed: int):
    """``rliable.library.get_interval_estimates`` (percentile CIs), seeded and quiet.

    rliable's stratified bootstraps draw their resample indices from numpy's *global*
    generator (``np.random.choice`` in ``update_indices``), not from ``random_state``:
    that generator is seeded here, and restored afterwards, so the same scores give
    the same intervals in every process.
    """
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # arch >= 7 prefers generator= over rliable's random_state=; the draws are the same
            warnings.simplefilter("ignore", FutureWarning)
            return library.get_interval_estimates(
                scores, func, method="percentile", reps=int(reps), confidence_interval_size=CONFIDENCE,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(saved)


def _iqm_fast(x: np.ndarray) -> float:
    """``scipy.stats.trim_mean(x, 0.25, axis=None)`` (what rliable's aggregate_iqm calls), in numpy."""
    v = np.sort(np.ravel(x))
    cut = int(0.25 * v.size)
    return float(v[cut:v.size - cut].mean())


def _aggregates_fast(x: np.ndarray) -> np.ndarray:
    # median over all runs: rliable's aggregate_median is the median over *tasks* of the
    # per-task means, which with one task (one scenario) is just the mean again.
    return np.array([float(np.mean(np.mean(x, axis=0))), float(np.median(x)), _iqm_fast(x)])


def _poi_fast(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's probability_of_improvement (Mann-Whitney U / (n_x n_y), ties 1/2, mean over tasks)."""
    per_task = [
        float(np.mean((x[:, t, None] > y[None, :, t]) + 0.5 * (x[:, t, None] == y[None, :, t])))
        for t in range(x.shape[1])
    ]
    return float(np.mean(per_task))


def _rliable_or_fast(fast: Any, reference: Any, *data: np.ndarray) -> Any:
    """The bootstrap statistic: ``fast`` when it equals rliable's ``reference`` on ``data``.

    rliable's functions call scipy once per resample (~1 ms: minutes for a paper-size
    study); the numpy versions compute the same numbers ~50x faster. Checked here on
    the real data; on any difference rliable's own function is used.
    """
    if np.allclose(np.asarray(fast(*data), dtype=float), np.asarray(reference(*data), dtype=float),
                   rtol=1e-9, atol=1e-12):
        return fast
    return reference


def _aggregate(metrics: Any):
    def reference(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), float(np.median(x)), metrics.aggregate_iqm(x)])

    return reference


def aggregate(
    scores: Mapping[str, Mapping[int, float]], reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, ArmStats]:
    """Mean, median and IQM per arm with stratified-bootstrap 95% CIs (see the module doc)."""
    library, metrics = rliable_modules()
    reference = _aggregate(metrics)
    out: dict[str, ArmStats] = {}
    for label, per_seed in scores.items():
        vals = np.array([per_seed[s] for s in sorted(per_seed)], dtype=float).reshape(-1, 1)
        st = ArmStats(label, len(vals), dict(per_seed))
        if len(vals) == 0:
            st.estimates = {k: Estimate(math.nan, None) for k in STATISTICS}
        elif len(vals) == 1:
            point = reference(vals)
            st.estimates = {k: Estimate(float(point[i]), None) for i, k in enumerate(STATISTICS)}
        else:
            point = reference(vals)  # rliable's own functions for the reported values
            func = _rliable_or_fast(_aggregates_fast, reference, vals)
            _, ci = _interval_estimates(library, {label: vals}, func, reps, seed)
            st.estimates = {
                k: Estimate(float(point[i]), (float(ci[label][0][i]), float(ci[label][1][i])))
                for i, k in enumerate(STATISTICS)
            }
        out[label] = st
    return out


def probability_of_improvement(
    scores: Mapping[str, Mapping[int, float]], reps: int = DEFAULT_REPS, seed: int = 0
) -> list[Improvement]:
    """``P(X > Y)`` for every ordered pair of arms with scores, with bootstrap 95% CIs."""
    library, metrics = rliable_modules()
    labels = [k for k, v in scores.items() if v]
    out: list[Improvement] = []
    for i, x in enumerate(labels):
        for y in labels[i + 1:]:
            sx = np.array([scores[x][s] for s in sorted(scores[x])], dtype=float).reshape(-1, 1)
            sy = np.array([scores[y][s] for s in sorted(scores[y])], dtype=float).reshape(-1, 1)
            p = float(metrics.probability_of_improvement(sx, sy))
            ci = None
            if len(sx) > 1 or len(sy) > 1:
                func = _rliable_or_fast(_poi_fast, metrics.probability_of_improvement, sx, sy)
                _, cis = _interval_estimates(library, {"pair": [sx, sy]}, func, reps, seed)
                ci = (float(np.ravel(cis["pair"])[0]), float(np.ravel(cis["pair"])[1]))
            out.append(Improvement(x, y, p, ci))
            out.append(Improvement(y, x, 1.0 - p, None if ci is None else (1.0 - ci[1], 1.0 - ci[0])))
    order = {k: i for i, k in enumerate(labels)}
    return sorted(out, key=lambda r: (order[r.x], order[r.y]))


def ci_overlaps(arms: Mapping[str, ArmStats], statistic: str) -> list[tuple[str, str]]:
    """Pairs of arms whose 95% CIs of ``statistic`` overlap (arms without a CI are skipped)."""
    labels = [k for k, a in arms.items() if a.estimates.get(statistic) and a.estimates[statistic].ci]
    out = []
    for i, x in enumerate(labels):
        for y in labels[i + 1:]:
            a, b = arms[x].estimates[statistic].ci, arms[y].estimates[statistic].ci
            if a[0] <= b[1] and b[0] <= a[1]:
                out.append((x, y))
    return out


def metric_stats(arms: Sequence[ArmData], reps: int = DEFAULT_REPS, seed: int = 0) -> dict[str, MetricStats]:
    """Everything the report's tables show, per metric (``return``, ``survival_s``)."""
    per_arm = {a.label: per_seed_scores(a) for a in arms}
    out = {}
    for metric in METRICS:
        scores = {label: s[metric] for label, s in per_arm.items()}
        agg = aggregate(scores, reps, seed)
        out[metric] = MetricStats(
            metric=metric, arms=agg, improvement=probability_of_improvement(scores, reps, seed),
            overlaps={k: ci_overlaps(agg, k) for k in ("mean", "iqm")},
        )
    return out


def bootstrap_mean_band(values: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95% percentile bootstrap band of the mean over rows (seeds) at each column (step)."""
    rng = np.random.RandomState(seed)
    n = values.shape[0]
    idx = rng.randint(0, n, size=(reps, n))
    means = values[idx].mean(axis=1)  # (reps, steps)
    lo, hi = np.percentile(means, [100 * (1 - CONFIDENCE) / 2, 100 * (1 + CONFIDENCE) / 2], axis=0)
    return lo, hi


__all__ = [
    "DEFAULT_REPS",
    "METRICS",
    "ArmStats",
    "Estimate",
    "Improvement",
    "MetricStats",
    "aggregate",
    "bootstrap_mean_band",
    "ci_overlaps",
    "metric_stats",
    "per_seed_scores",
    "probability_of_improvement",
    "rliable_modules",
]
