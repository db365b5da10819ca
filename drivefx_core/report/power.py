"""How many seeds would separate two arms? A bootstrap power estimate from a study's scores.

For a pair of arms X, Y with measured per-seed scores (``stats.per_seed_scores``) and a
number of seeds ``n`` from :data:`SEED_GRID`:

1. draw ``n`` seeds of X and ``n`` of Y with replacement from the measured ones
   (a plausible study with ``n`` seeds per arm): ``outer`` times;
2. for each such study, a 95% percentile bootstrap CI (``inner`` resamples, the report's
   method for one arm) of the difference ``stat(X) - stat(Y)``, for stat = mean and IQM;
3. power(n) = the fraction of those studies whose CI excludes 0.

``seeds_needed`` is the smallest ``n`` of the grid with power >= :data:`TARGET_POWER`
(80%), or ``None`` when even the largest ``n`` does not reach it ("not separable" with
any affordable number of seeds, e.g. two arms that score the same). The estimate
treats the measured seeds as the whole population: with few seeds it is itself
uncertain (a 5-seed study cannot know its arms' spread well), so read it as an order
of magnitude. All draws come from ``numpy.random.RandomState(seed)``: a study gives
the same numbers every time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

SEED_GRID = (2, 3, 5, 8, 10, 15, 20, 30, 50)
TARGET_POWER = 0.8
CONFIDENCE = 0.95
DEFAULT_OUTER = 100
DEFAULT_INNER = 100
STATS = ("mean", "iqm")


def _mean_iqm(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and IQM (25% trimmed mean, as rliable's aggregate_iqm) over the last axis."""
    n = samples.shape[-1]
    s = np.sort(samples, axis=-1)
    cut = int(0.25 * n)
    return samples.mean(axis=-1), s[..., cut:n - cut].mean(axis=-1)


def power_at(x: Sequence[float], y: Sequence[float], n: int, *, outer: int = DEFAULT_OUTER,
             inner: int = DEFAULT_INNER, rng: np.random.RandomState | None = None) -> dict[str, float]:
    """Power of an ``n``-seed-per-arm study to separate X from Y: {stat: fraction of CIs excluding 0}."""
    rng = rng or np.random.RandomState(0)
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    sx = x[rng.randint(0, len(x), size=(outer, n))]  # the simulated studies
    sy = y[rng.randint(0, len(y), size=(outer, n))]
    # inner bootstrap of each simulated study (a resample of its own n seeds)
    ix = rng.randint(0, n, size=(outer, inner, n))
    iy = rng.randint(0, n, size=(outer, inner, n))
    rows = np.arange(outer)[:, None, None]
    bx, by = sx[rows, ix], sy[rows, iy]  # (outer, inner, n)
    mx, qx = _mean_iqm(bx)
    my, qy = _mean_iqm(by)
    alpha = 100 * (1 - CONFIDENCE) / 2
    out = {}
    for stat, d in (("mean", mx - my), ("iqm", qx - qy)):
        lo, hi = np.percentile(d, [alpha, 100 - alpha], axis=1)
        out[stat] = float(np.mean((lo > 0) | (hi < 0)))
    return out


def pair_power(x: Sequence[float], y: Sequence[float], *, grid: Sequence[int] = SEED_GRID,
               outer: int = DEFAULT_OUTER, inner: int = DEFAULT_INNER, seed: int = 0) -> dict[str, Any]:
    """Power over ``grid`` for both statistics and the seeds each needs (``None``: more than the grid).

    The grid is walked upwards and stops once both statistics reach the target power.
    """
    rng = np.random.RandomState(seed)
    power: dict[str, dict[int, float]] = {s: {} for s in STATS}
    needed: dict[str, int | None] = {s: None for s in STATS}
    for n in grid:
        p = power_at(x, y, int(n), outer=outer, inner=inner, rng=rng)
        for stat in STATS:
            power[stat][int(n)] = p[stat]
            if needed[stat] is None and p[stat] >= TARGET_POWER:
                needed[stat] = int(n)
        if all(v is not None for v in needed.values()):
            break
    return {"power": power, "seeds_needed": needed}


def seed_power(scores: Mapping[str, Mapping[int, float]], *, grid: Sequence[int] = SEED_GRID,
               outer: int = DEFAULT_OUTER, inner: int = DEFAULT_INNER, seed: int = 0) -> list[dict[str, Any]]:
    """Every pair of arms with >= 2 measured seeds each: observed differences, power, seeds needed."""
    labels = [k for k, v in scores.items() if len(v) >= 2]
    out = []
    for i, a in enumerate(labels):
        for b in labels[i + 1:]:
            x = [scores[a][s] for s in sorted(scores[a])]
            y = [scores[b][s] for s in sorted(scores[b])]
            (mx, qx), (my, qy) = (tuple(float(v) for v in _mean_iqm(np.asarray(v, dtype=float)))
                                  for v in (x, y))
            res = pair_power(x, y, grid=grid, outer=outer, inner=inner, seed=seed)
            out.append({
                "x": a, "y": b, "n_seeds": {a: len(x), b: len(y)},
                "difference": {"mean": mx - my, "iqm": qx - qy},
                "seeds_needed": res["seeds_needed"],
                "power": {stat: {str(n): p for n, p in res["power"][stat].items()} for stat in STATS},
            })
    return out


def method() -> dict[str, Any]:
    """The settings, for report.json."""
    return {"grid": list(SEED_GRID), "target_power": TARGET_POWER, "confidence": CONFIDENCE,
            "outer": DEFAULT_OUTER, "inner": DEFAULT_INNER,
            "how": "resample n seeds per arm with replacement from the measured per-seed scores; "
                   "power = fraction of those n-seed studies whose 95% percentile bootstrap CI of "
                   "the difference (mean, IQM) excludes 0; seeds_needed = smallest n with power >= 0.8"}


__all__ = ["SEED_GRID", "TARGET_POWER", "method", "pair_power", "power_at", "seed_power"]
