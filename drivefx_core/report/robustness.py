"""The report's Robustness section, from ``STUDY/robustness/matrix.json`` (``drivefx robustness``).

Figures: a heatmap of conditions x arms (IQM survival time, and its change from
in-distribution printed in each cell) and, per perturbation, the IQM survival
time against the level (level 0 = in-distribution) with 95% CIs, one line per arm.
The section is absent when the study has no matrix.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drivefx_core.report.figures import DPI, PALETTE, figure_meta, save

METRIC = "survival_s"


def _rows(matrix: Mapping[str, Any], metric: str) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["arm"], r["condition"]): r for r in matrix["rows"] if r["metric"] == metric}


def heatmap_figure(matrix: Mapping[str, Any], metric: str = METRIC):
    """Conditions (rows) x arms (columns): colour = IQM, text = IQM and the change from in-distribution."""
    from matplotlib.figure import Figure

    rows = _rows(matrix, metric)
    arms = list(matrix["arms"])
    conds = [c["id"] for c in matrix["conditions"]]
    values = np.array([[_f((rows.get((a, c)) or {}).get("iqm")) for a in arms] for c in conds], dtype=float)
    fig = Figure(figsize=(2.6 + 1.25 * len(arms), 1.2 + 0.26 * len(conds)), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(np.ma.masked_invalid(values), aspect="auto", cmap="viridis")
    ax.set_yticks(range(len(conds)))
    ax.set_yticklabels(conds, fontsize=7)
    ax.set_xticks(range(len(arms)))
    ax.set_xticklabels(arms, rotation=20 if len(arms) > 3 else 0, ha="right" if len(arms) > 3 else "center",
                       fontsize=8)
    for i, c in enumerate(conds):
        for j, a in enumerate(arms):
            r = rows.get((a, c)) or {}
            v, d = _f(r.get("iqm")), _f(r.get("drop_iqm"))
            if not math.isfinite(v):
                continue
            txt = f"{v:.2f}"
            if c != "in_distribution" and math.isfinite(d):
                txt += f" ({0.0 - d + 0.0:+.2f})"  # the change from in-distribution: negative = worse
            ax.text(j, i, txt, ha="center", va="center", fontsize=6.5, color="white")
    cb = fig.colorbar(im, ax=ax, shrink=0.6)
    cb.set_label(f"IQM {metric}", fontsize=8)
    ax.set_title(f"IQM {metric} over seeds (in brackets: change from in-distribution)", fontsize=9)
    return fig, figure_meta(fig, "robustness_heatmap")


def curves_figure(matrix: Mapping[str, Any], metric: str = METRIC):
    """One panel per perturbation: IQM against level (0 = in-distribution), 95% CI bars, per arm."""
    from matplotlib.figure import Figure

    rows = _rows(matrix, metric)
    arms = list(matrix["arms"])
    perts = list(dict.fromkeys(r["perturbation"] for r in matrix["rows"] if r.get("perturbation")))
    n = max(1, len(perts))
    cols = min(5, n)
    nrows = int(math.ceil(n / cols))
    fig = Figure(figsize=(2.6 * cols, 2.3 * nrows + 0.5), dpi=DPI, layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, cols, squeeze=False)).ravel()
    for ax, p in zip(axes, perts, strict=False):
        for k, a in enumerate(arms):
            pts = [(0, rows.get((a, "in_distribution")))]
            pts += [(lv, rows.get((a, f"{p}={lv}"))) for lv in (1, 2, 3)]
            pts = [(lv, r) for lv, r in pts if r and r.get("iqm") is not None]
            if not pts:
                continue
            xs = [lv for lv, _ in pts]
            ys = [r["iqm"] for _, r in pts]
            lo = [r["iqm"] - r["iqm_ci95_low"] if r.get("iqm_ci95_low") is not None else 0 for _, r in pts]
            hi = [r["iqm_ci95_high"] - r["iqm"] if r.get("iqm_ci95_high") is not None else 0 for _, r in pts]
            x = np.array(xs) + 0.04 * (k - (len(arms) - 1) / 2)  # arms side by side
            colour = PALETTE[k % len(PALETTE)]
            (line,) = ax.plot(x, ys, marker="o", markersize=3, linewidth=1.2, color=colour, label=a)
            line.set_gid(f"line:{a}")
            ax.errorbar(x, ys, yerr=[lo, hi], fmt="none", capsize=2, linewidth=1.0, color=colour)
        ax.set_title(p, fontsize=9)
        ax.set_xticks([0, 1, 2, 3])
        ax.set_xlabel("level", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[len(perts):]:
        ax.set_visible(False)
    if perts:
        axes[0].set_ylabel(f"IQM {metric}", fontsize=8)
        axes[0].legend(fontsize=7)
    fig.suptitle(f"IQM {metric} over seeds against perturbation level (0 = in-distribution), 95% "
                 "stratified-bootstrap CIs", fontsize=9)
    return fig, figure_meta(fig, "robustness_curves")


def _f(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def robustness_record(study: Path, out: Path) -> tuple[dict[str, Any] | None, list[Path]]:
    """Figures into ``out`` and the section's record, or ``(None, [])`` without a matrix."""
    from drivefx_core.robustness.matrix import ROBUSTNESS_DIR, read_matrix

    matrix = read_matrix(study)
    if matrix is None:
        return None, []
    files = []
    figs: dict[str, Any] = {}
    fig, meta = heatmap_figure(matrix)
    save(fig, out / "robustness_heatmap.png")
    figs["heatmap"] = {**meta, "file": "robustness_heatmap.png"}
    files.append(out / "robustness_heatmap.png")
    if any(r.get("perturbation") for r in matrix["rows"]):
        fig, meta = curves_figure(matrix)
        save(fig, out / "robustness_curves.png")
        figs["curves"] = {**meta, "file": "robustness_curves.png"}
        files.append(out / "robustness_curves.png")
    examples = study / ROBUSTNESS_DIR / "perturbations.png"
    if examples.is_file():
        shutil.copyfile(examples, out / "perturbations.png")
        figs["examples"] = {"file": "perturbations.png"}
        files.append(out / "perturbations.png")
    return {"matrix": matrix, "figures": figs}, files


def blocks(rec: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """The section as document blocks (see :func:`drivefx_core.report.document.blocks`)."""
    m = rec["matrix"]
    figs = rec["figures"]
    b: list[tuple[Any, ...]] = [("h2", "Robustness")]
    b.append(("p", f"Every finished trial evaluated under {len(m['conditions'])} conditions (in-distribution, "
                   f"other scenarios with the same action space, perturbations at levels 1-3; "
                   f"docs/robustness.md), {m['episodes']} episode(s) each on the trial's fixed evaluation "
                   f"seeds. Per-seed score = mean over the episodes; IQM over seeds with 95% stratified-"
                   f"bootstrap CIs ({m['reps']} resamples); drop = IQM over seeds of (in-distribution - "
                   f"condition), paired by seed. Other scenarios score their own reward: compare survival "
                   f"there. Matrix files: `robustness/matrix.csv`, `robustness/matrix.json`."))
    if m.get("notices"):
        b.append(("list", list(m["notices"])))
    rows = _rows(m, METRIC)
    table = []
    for c in m["conditions"]:
        cells = [c["id"]]
        for a in m["arms"]:
            r = rows.get((a, c["id"])) or {}
            cells.append(_est(r, "iqm") + ("" if c["id"] == "in_distribution" else f"; drop {_est(r, 'drop')}"))
        table.append(cells)
    b.append(("table", ["condition", *(f"{a}: IQM survival s [95% CI]" for a in m["arms"])], table))
    b.append(("img", figs["heatmap"]["file"], "IQM survival time per arm and condition; in brackets the change "
              "from in-distribution, i.e. minus the drop (IQM of the per-seed drops): negative = worse."))
    if "curves" in figs:
        b.append(("img", figs["curves"]["file"], "IQM survival time against the perturbation's level "
                  "(level 0 = in-distribution), bars = 95% stratified-bootstrap CIs, one line per arm."))
    if "examples" in figs:
        b.append(("img", figs["examples"]["file"], "One observation per perturbation and level (the newest "
                  "frame after 5 zero-steering steps of one evaluation race, this study's frame size)."))
    return b


def _est(r: Mapping[str, Any], key: str) -> str:
    v = r.get("iqm" if key == "iqm" else "drop_iqm")
    if v is None:
        return "n/a"
    lo, hi = (r.get("iqm_ci95_low"), r.get("iqm_ci95_high")) if key == "iqm" else \
        (r.get("drop_ci95_low"), r.get("drop_ci95_high"))
    return f"{v:.2f} [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else f"{v:.2f} (CI n/a)"


__all__ = ["blocks", "curves_figure", "heatmap_figure", "robustness_record"]
