"""The report's learning diagnostics: can each arm see, does it get gradient, does its policy move?

Read from the files the trials wrote, nothing recomputed: the signal check of
each trial's step-0 network (``status.json``'s ``signal``, :mod:`drivefx_core.signalcheck`),
the per-update rows of ``diagnostics.csv`` (:mod:`drivefx_core.diagnostics`:
gradient and update norms over weight norms, feature spread and scale, dormant
units) and SB3's own per-update log in ``progress.csv`` (``train/approx_kl``,
``train/clip_fraction``, ``train/explained_variance``, ``train/std``), which every
trial has, including those trained before drivefx recorded diagnostics.

Per arm, each number is the mean over its finished seeds of that seed's value
at the first update and at the end (the mean of its last :data:`TAIL` updates).

:func:`learning_flags` names the seeds whose files show a network that could not
learn, whatever its score: a value function that never explained anything
(explained variance at most :data:`FLAT_EXPLAINED_VARIANCE` in every update after
the first :data:`WARMUP_UPDATES`; the committed study's from-scratch BatchNorm arms
under ``freeze``, issue #24), or a first layer that gets no gradient (below the
signal check's threshold in at least half of those updates: ResNet-18 after its
first update under frozen statistics).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from drivefx_core.report.data import StudyData, read_csv_rows
from drivefx_core.signalcheck import MIN_GRADIENT_RATIO
from drivefx_core.trialfolder import DIAGNOSTICS_FILE, PROGRESS_FILE

#: updates averaged for an arm's "end" value
TAIL = 10
#: (column of diagnostics.csv, label) shown per arm
DIAG_COLUMNS: tuple[tuple[str, str], ...] = (
    ("feature_scale", "feature scale"),
    ("feature_spread", "feature spread"),
    ("grad_ratio_first", "first layer grad/weight"),
    ("grad_ratio_min", "smallest grad/weight"),
    ("update_ratio_median", "median update/weight"),
    ("dormant_fraction", "dormant units"),
)
#: (column of progress.csv, label)
PPO_COLUMNS: tuple[tuple[str, str], ...] = (
    ("train/approx_kl", "approx KL"),
    ("train/clip_fraction", "clip fraction"),
    ("train/explained_variance", "explained variance"),
    ("train/std", "action std"),
)
FIGURE = "diagnostics.png"
#: updates left out of the flags: a value function starts at 0 and takes a few updates
WARMUP_UPDATES = 10
#: explained variance at or below this in every later update: the value function learned nothing
FLAT_EXPLAINED_VARIANCE = 0.01


def _float(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _series(rows: Sequence[Mapping[str, str]], column: str, step: str) -> list[tuple[float, float]]:
    out = []
    for r in rows:
        s, v = _float(r.get(step)), _float(r.get(column))
        if s is not None and v is not None:
            out.append((s, v))
    return out


def _first_end(series: Sequence[tuple[float, float]]) -> tuple[float | None, float | None]:
    if not series:
        return None, None
    tail = [v for _, v in series[-TAIL:]]
    return series[0][1], sum(tail) / len(tail)


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def learning_flags(ppo: Sequence[Mapping[str, str]], diag: Sequence[Mapping[str, str]]) -> list[str]:
    """What one trial's files say it could not learn (module docstring); empty: nothing flagged."""
    flags = []
    ev = [v for _, v in _series(ppo, "train/explained_variance", "time/total_timesteps")][WARMUP_UPDATES:]
    if ev and max(ev) <= FLAT_EXPLAINED_VARIANCE:
        flags.append(f"value function explained nothing (explained variance <= {FLAT_EXPLAINED_VARIANCE:g} "
                     f"in all {len(ev)} updates after the first {WARMUP_UPDATES})")
    dead, updates = first_layer_starved(diag)
    if updates and 2 * dead >= updates:
        flags.append(f"first layer got no gradient (grad/weight < {MIN_GRADIENT_RATIO:g} in {dead} of "
                     f"{updates} updates after the first)")
    return flags


def first_layer_starved(diag: Sequence[Mapping[str, str]]) -> tuple[int, int]:
    """In how many of a trial's updates after the first its first layer got a gradient below the
    signal check's threshold (``MIN_GRADIENT_RATIO`` of its weights), and of how many logged."""
    grad = [v for _, v in _series(diag, "grad_ratio_first", "timesteps")][1:]
    return sum(1 for v in grad if v < MIN_GRADIENT_RATIO), len(grad)


def diagnostics_record(data: StudyData) -> dict[str, Any]:
    """Per arm: the step-0 signal check, and first/end values of every diagnostic (module docstring)."""
    arms: list[dict[str, Any]] = []
    recorded = False
    for arm in data.arms:
        done = arm.done
        signals = [t.status.get("signal") for t in done if isinstance(t.status.get("signal"), dict)]
        per_seed: dict[str, dict[str, list[float | None]]] = {}
        curves: dict[str, list[list[tuple[float, float]]]] = {}
        flags: dict[str, list[str]] = {}
        for t in done:
            diag = read_csv_rows(Path(t.folder) / DIAGNOSTICS_FILE)
            ppo = read_csv_rows(Path(t.folder) / PROGRESS_FILE)
            recorded = recorded or bool(diag)
            if found := learning_flags(ppo, diag):
                flags[str(t.seed)] = found
            for column, _ in DIAG_COLUMNS:
                s = _series(diag, column, "timesteps")
                first, end = _first_end(s)
                per_seed.setdefault(column, {"first": [], "end": []})
                per_seed[column]["first"].append(first)
                per_seed[column]["end"].append(end)
                curves.setdefault(column, []).append(s)
            for column, _ in PPO_COLUMNS:
                s = _series(ppo, column, "time/total_timesteps")
                first, end = _first_end(s)
                per_seed.setdefault(column, {"first": [], "end": []})
                per_seed[column]["first"].append(first)
                per_seed[column]["end"].append(end)
                curves.setdefault(column, []).append(s)
        arms.append({
            "label": arm.label,
            "seeds": [t.seed for t in done],
            "signal": {
                "recorded": len(signals),
                "spread": _mean([min(s.get("spread_acting", math.inf), s.get("spread_learning", math.inf))
                                 for s in signals]),
                "feature_scale": _mean([s.get("feature_scale") for s in signals]),
                "min_gradient_ratio": _mean([s.get("min_gradient_ratio") for s in signals]),
                "passed": all(s.get("passed") for s in signals) if signals else None,
            },
            "values": {c: {"first": _mean(v["first"]), "end": _mean(v["end"])} for c, v in per_seed.items()},
            "curves": curves,
            "flags": flags,
        })
    return {"recorded": recorded, "tail": TAIL, "arms": arms}


def diagnostics_figure(rec: Mapping[str, Any], out: Path) -> str | None:
    """Per-update curves (mean over seeds on each seed's own steps) of each arm; the file name, or None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(c, label, c in ("feature_scale", "grad_ratio_first", "update_ratio_median", "train/approx_kl"))
              for c, label in (*PPO_COLUMNS[:3], *(DIAG_COLUMNS if rec["recorded"] else ()))]
    panels = [p for p in panels if any(any(s for s in a["curves"].get(p[0], [])) for a in rec["arms"])]
    if not panels:
        return None
    cols = 3
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, (column, label, log) in zip(axes.flat, panels, strict=False):
        for arm in rec["arms"]:
            for i, s in enumerate(arm["curves"].get(column, [])):
                if s:
                    xs, ys = zip(*s, strict=True)
                    ax.plot(xs, ys, lw=0.8, alpha=0.6, label=arm["label"] if i == 0 else None,
                            color=f"C{rec['arms'].index(arm)}")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("steps", fontsize=8)
        if log:
            ax.set_yscale("log")
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / FIGURE, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return FIGURE


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    return f"{v:.2g}"


def diagnostics_blocks(rec: Mapping[str, Any] | None) -> list[tuple[Any, ...]]:
    """The report's "Learning diagnostics" section."""
    b: list[tuple[Any, ...]] = [("h2", "Learning diagnostics")]
    if not rec:
        b.append(("p", "Not recorded in this report."))
        return b
    b.append(("p", "Can each arm see, does it get gradient, does its policy move? From each trial's "
                   "files: the signal check of its step-0 network (status.json), its per-update "
                   "diagnostics (diagnostics.csv) and SB3's per-update log (progress.csv). Each value is "
                   f"the mean over finished seeds of the seed's first update -> its last {rec['tail']} "
                   "updates. A flat learning curve with a high KL means the policy moves but does not "
                   "improve; a low KL and clip fraction mean it barely moves; a tiny feature scale or "
                   "gradient means the network cannot tell frames apart or learn."))
    head = ["arm", "signal at step 0 (spread / scale / min grad)", *(label for _, label in PPO_COLUMNS)]
    rows = []
    for a in rec["arms"]:
        s = a["signal"]
        sig = (f"{_fmt(s['spread'])} / {_fmt(s['feature_scale'])} / {_fmt(s['min_gradient_ratio'])}"
               f"{'' if s['passed'] is not False else ' (fails)'}" if s["recorded"] else "not recorded")
        cells = [f"{_fmt(a['values'].get(c, {}).get('first'))} -> {_fmt(a['values'].get(c, {}).get('end'))}"
                 for c, _ in PPO_COLUMNS]
        rows.append([f"`{a['label']}`", sig, *cells])
    b.append(("table", head, rows))
    if rec["recorded"]:
        head = ["arm", *(label for _, label in DIAG_COLUMNS)]
        rows = [[f"`{a['label']}`", *(f"{_fmt(a['values'].get(c, {}).get('first'))} -> "
                                      f"{_fmt(a['values'].get(c, {}).get('end'))}" for c, _ in DIAG_COLUMNS)]
                for a in rec["arms"]]
        b.append(("table", head, rows))
    else:
        b.append(("p", "These trials predate drivefx's per-update diagnostics (diagnostics.csv): only "
                       "the signal check's and SB3's numbers are shown; a rerun records them."))
    flagged = [(a["label"], a.get("flags") or {}) for a in rec["arms"] if a.get("flags")]
    if flagged:
        b.append(("p", "Seeds whose files show a network that could not learn, whatever its score:"))
        items = []
        for label, by_seed in flagged:
            # seeds with the same flags are named together
            groups: dict[tuple[str, ...], list[str]] = {}
            for seed, found in by_seed.items():
                groups.setdefault(tuple(found), []).append(seed)
            for found, seeds in groups.items():
                items.append(f"`{label}` seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)}: "
                             f"{'; '.join(found)}")
        b.append(("list", items))
    else:
        b.append(("p", "No seed's files show a value function that learned nothing or a first layer "
                       "without gradient."))
    if rec.get("figure"):
        b.append(("img", rec["figure"], "Learning diagnostics per update"))
    return b


__all__ = ["DIAG_COLUMNS", "FLAT_EXPLAINED_VARIANCE", "first_layer_starved", "PPO_COLUMNS", "TAIL", "WARMUP_UPDATES",
           "diagnostics_blocks", "diagnostics_figure", "diagnostics_record", "learning_flags"]
