"""The report's figures, drawn headless with matplotlib's object API (no display, no pyplot).

Each ``*_figure`` function returns ``(Figure, meta)``: ``meta`` describes what the
Axes hold (read back from the Axes, not from the inputs), so a test or the
report's JSON can check one series per arm without looking at pixels.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

if "matplotlib.pyplot" not in sys.modules:  # never ask for a display; leave a user's pyplot alone
    import matplotlib

    matplotlib.use("Agg")

from matplotlib.figure import Figure  # noqa: E402

from drivefx_core.report.data import ArmData  # noqa: E402
from drivefx_core.report.stats import DEFAULT_REPS, MetricStats, bootstrap_mean_band  # noqa: E402

GRID_POINTS = 200
DPI = 110
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")


def arm_styles(arms: Sequence[ArmData]) -> dict[str, dict[str, Any]]:
    """One colour per base extractor; pretrained arms dashed with hollow markers."""
    colours: dict[str, str] = {}
    out = {}
    for a in arms:
        c = colours.setdefault(a.extractor, PALETTE[len(colours) % len(PALETTE)])
        out[a.label] = {"color": c, "linestyle": "--" if a.pretrained else "-",
                        "marker_face": "white" if a.pretrained else c}
    return out


def common_grid(curves: Sequence[Sequence[tuple[float, float]]], points: int = GRID_POINTS) -> np.ndarray:
    """Step grid shared by all seeds: from the latest first step to the earliest last step."""
    starts = [c[0][0] for c in curves if c]
    ends = [c[-1][0] for c in curves if c]
    lo, hi = max(starts), min(ends)
    if hi <= lo:  # no common range (or one point each): the union, no extrapolation guard
        xs = sorted({x for c in curves for x, _ in c})
        return np.array(xs, dtype=float)
    n = min(points, max(len(c) for c in curves) * 4)
    return np.linspace(lo, hi, max(n, 2))


def interpolate(curves: Sequence[Sequence[tuple[float, float]]], grid: np.ndarray) -> np.ndarray:
    """``(seeds, len(grid))``: each seed's curve linearly interpolated onto ``grid``."""
    rows = []
    for c in curves:
        x = np.array([p[0] for p in c], dtype=float)
        y = np.array([p[1] for p in c], dtype=float)
        rows.append(np.interp(grid, x, y))
    return np.vstack(rows)


def axes_meta(ax: Any) -> dict[str, Any]:
    """What an Axes shows: labelled lines, and collections tagged with an arm (``gid``)."""
    series = []
    for line in ax.get_lines():
        label = line.get_label()
        if label and not label.startswith("_"):
            gid = line.get_gid() or ""
            series.append({"arm": gid.partition(":")[2] or None, "label": label, "kind": "line",
                           "points": len(line.get_xdata()), "linestyle": line.get_linestyle()})
    collections = []
    for coll in ax.collections:
        gid = coll.get_gid()
        if gid:
            kind, _, arm = gid.partition(":")
            n = len(coll.get_offsets()) if kind == "points" else None
            collections.append({"arm": arm, "kind": kind, **({"points": n} if n is not None else {})})
    return {"title": ax.get_title(), "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(),
            "series": series, "collections": collections}


def figure_meta(fig: Figure, name: str) -> dict[str, Any]:
    w, h = fig.get_size_inches()
    return {"name": name, "size_px": [int(round(w * DPI)), int(round(h * DPI))],
            "axes": [axes_meta(ax) for ax in fig.axes if ax.get_label() != "<colorbar>"]}


def save(fig: Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format=path.suffix.lstrip(".") or "png")


# -- learning curves (paper Fig. 6 / 7) ----------------------------------------------------


def _curve_panel(ax: Any, arms: Sequence[ArmData], styles: Mapping[str, Mapping[str, Any]],
                 curve_of: Any, reps: int) -> list[str]:
    """Mean over seeds with a 95% bootstrap band, one line per arm; returns arms without data."""
    no_data = []
    for arm in arms:
        curves = [c for c in (curve_of(t) for t in arm.done) if c]  # finished trials only
        if not curves:
            no_data.append(arm.label)
            continue
        grid = common_grid(curves)
        ys = interpolate(curves, grid)
        st = styles[arm.label]
        n = len(curves)
        (line,) = ax.plot(grid, ys.mean(axis=0), color=st["color"], linestyle=st["linestyle"],
                          linewidth=1.8, label=f"{arm.label} (n={n})")
        line.set_gid(f"line:{arm.label}")
        if n >= 2:
            lo, hi = bootstrap_mean_band(ys, reps=reps)
            band = ax.fill_between(grid, lo, hi, color=st["color"], alpha=0.18, linewidth=0)
            band.set_gid(f"band:{arm.label}")
    if no_data:
        ax.text(0.01, 0.01, "no data: " + ", ".join(no_data), transform=ax.transAxes, fontsize=8,
                color="#a00", va="bottom")
    if ax.get_lines():
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, "no curve logged", transform=ax.transAxes, ha="center", va="center")
    ax.grid(alpha=0.3)
    ax.set_xlabel("environment steps")
    return no_data


def learning_curves_figure(arms: Sequence[ArmData], reps: int = DEFAULT_REPS) -> tuple[Figure, dict[str, Any]]:
    """Return against environment steps: training episodes (Fig. 6/7) and deterministic evaluation."""
    styles = arm_styles(arms)
    fig = Figure(figsize=(12, 4.6), dpi=DPI, layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    no1 = _curve_panel(ax1, arms, styles, lambda t: t.train_curve, reps)
    ax1.set_title("Training episode return (rollout/ep_rew_mean)")
    ax1.set_ylabel("episode return")
    no2 = _curve_panel(ax2, arms, styles, lambda t: [(s, r) for s, r, _ in t.eval_curve], reps)
    ax2.set_title("Evaluation return (deterministic, fixed seeds)")
    ax2.set_ylabel("mean evaluation return")
    fig.suptitle("Learning curves: mean over seeds, shaded 95% bootstrap CI of the mean "
                 "(dashed: pretrained)", fontsize=10)
    meta = figure_meta(fig, "learning_curves")
    meta["no_data"] = {"training": no1, "evaluation": no2}
    return fig, meta


# -- final scores (paper Fig. 8) -----------------------------------------------------------


def _score_panel(ax: Any, arms: Sequence[ArmData], styles: Mapping[str, Mapping[str, Any]],
                 ms: MetricStats, ylabel: str) -> None:
    rng = np.random.RandomState(0)
    labels = []
    for i, arm in enumerate(arms):
        st = styles[arm.label]
        a = ms.arms.get(arm.label)
        labels.append(arm.label)
        vals = [] if a is None else [a.per_seed[s] for s in sorted(a.per_seed)]
        if not vals:
            ax.text(i, 0.5, "no finished\nseed", transform=ax.get_xaxis_transform(), ha="center",
                    va="center", fontsize=8, color="#a00")
            continue
        box = ax.boxplot([vals], positions=[i], widths=0.5, patch_artist=True, showfliers=False,
                         medianprops={"color": "black"}, manage_ticks=False)
        for patch in box["boxes"]:
            patch.set_facecolor(st["color"])
            patch.set_alpha(0.25)
            patch.set_linestyle(st["linestyle"])
        x = i + rng.uniform(-0.12, 0.12, len(vals))
        pts = ax.scatter(x, vals, s=30, color=st["color"], edgecolor=st["color"],
                         facecolor=st["marker_face"], zorder=3, linewidths=1.2)
        pts.set_gid(f"points:{arm.label}")
        mean = a.estimates["mean"]
        if mean.ci is not None:
            ax.errorbar([i + 0.3], [mean.value], yerr=[[mean.value - mean.ci[0]], [mean.ci[1] - mean.value]],
                        fmt="D", color="black", markersize=5, capsize=3, zorder=4)
        else:
            ax.plot([i + 0.3], [mean.value], "D", color="black", markersize=5, zorder=4)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=20 if len(labels) > 3 else 0, ha="right" if len(labels) > 3 else "center",
                       fontsize=9)
    ax.set_xlim(-0.6, len(labels) - 0.3)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def scores_figure(arms: Sequence[ArmData], stats: Mapping[str, MetricStats]) -> tuple[Figure, dict[str, Any]]:
    """Survival time (Fig. 8) and return per arm: per-seed points, box over seeds, mean with 95% CI."""
    styles = arm_styles(arms)
    fig = Figure(figsize=(12, 4.6), dpi=DPI, layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    _score_panel(ax1, arms, styles, stats["survival_s"], "survival time (s)")
    ax1.set_title("Survival time per seed (mean over its evaluation episodes)")
    _score_panel(ax2, arms, styles, stats["return"], "episode return")
    ax2.set_title("Evaluation return per seed (mean over its evaluation episodes)")
    fig.suptitle("Points: one per seed; box: spread over seeds; diamond: mean with 95% "
                 "stratified-bootstrap CI", fontsize=10)
    return fig, figure_meta(fig, "scores")


__all__ = [
    "arm_styles",
    "axes_meta",
    "common_grid",
    "figure_meta",
    "interpolate",
    "learning_curves_figure",
    "save",
    "scores_figure",
]
