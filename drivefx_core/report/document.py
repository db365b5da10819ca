"""The report as documents: one self-contained HTML page and a Markdown file.

Both are rendered from the same blocks, built from ``report.json``'s dict, so
they always say the same. The HTML embeds every PNG and GIF as base64: it opens
from disk, mailed or copied alone, without a server.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivefx_core.numbers import human
from drivefx_core.provenance import atomic_write_text

Block = tuple[Any, ...]

STAT_NAMES = {"mean": "mean", "median": "median", "iqm": "IQM"}
METRIC_TITLES = {"return": ("Evaluation return", 2), "survival_s": ("Survival time (s)", 2)}


def _num(x: Any, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{nd}f}"


def _est(e: dict[str, Any] | None, nd: int) -> str:
    if not e or e.get("value") is None:
        return "n/a"
    ci = e.get("ci95")
    return f"{_num(e['value'], nd)} [{_num(ci[0], nd)}, {_num(ci[1], nd)}]" if ci else f"{_num(e['value'], nd)} (CI n/a)"


def blocks(rec: dict[str, Any]) -> list[Block]:
    """The report's content, in order, as format-neutral blocks."""
    arms = rec["arms"]
    ev = rec["evaluation"]
    b: list[Block] = [("h1", f"drivefx report: {Path(rec['study']).name}")]
    seeds_line = ", ".join(str(s) for s in rec["seeds"]) or "none"
    names = ", ".join(a["label"] for a in arms) or "none"
    b.append(("p", f"Scenario **{rec['scenario']}**, **{rec['steps']:,}** training steps per trial, "
                   f"{len(rec['seeds'])} seed(s) per extractor (seeds {seeds_line}), {len(arms)} "
                   f"extractor(s): {names}. Final evaluation: "
                   f"{ev.get('episodes')} episodes per trial on fixed seeds "
                   f"{_seed_range(ev.get('seeds', []))}, "
                   f"{'deterministic' if ev.get('deterministic', True) else 'stochastic'} actions. "
                   f"Study folder `{rec['study']}`."))
    if rec["warnings"]:
        b.append(("warn", rec["warnings"]))
    else:
        b.append(("p", "No warnings: every trial finished, at least 3 seeds per extractor, "
                       "and no overlapping confidence intervals."))

    # -- scores
    b.append(("h2", "Scores"))
    b.append(("p", "Per-seed score = mean over that seed's final evaluation episodes. Aggregates over "
                   "seeds with 95% stratified-bootstrap confidence intervals (rliable; "
                   f"{rec['statistics']['reps']} resamples). IQM = interquartile mean."))
    for metric, (title, nd) in METRIC_TITLES.items():
        m = rec["metrics"][metric]["arms"]
        rows = []
        for a in arms:
            s = m.get(a["label"], {})
            rows.append([a["label"], f"{len(a['seeds_done'])}/{a['seeds_total']}",
                         *(_est(s.get(k), nd) for k in STAT_NAMES)])
        b.append(("h3", title))
        b.append(("table", ["extractor", "seeds", *(f"{v} [95% CI]" for v in STAT_NAMES.values())], rows))
    b.append(("h3", "Probability of improvement"))
    b.append(("p", "P(row > column): the probability that a random seed of the row extractor scores "
                   "higher than a random seed of the column extractor (rliable), with a 95% bootstrap CI."))
    labels = [a["label"] for a in arms if a["seeds_done"]]
    for metric, (title, _) in METRIC_TITLES.items():
        poi = {(p["x"], p["y"]): p for p in rec["metrics"][metric]["probability_of_improvement"]}
        rows = []
        for x in labels:
            row = [x]
            for y in labels:
                p = poi.get((x, y))
                row.append("-" if x == y or p is None else _est({"value": p["p_x_better"], "ci95": p["ci95"]}, 2))
            rows.append(row)
        if rows:
            b.append(("table", [f"{title}: P(row > column)", *labels], rows))

    b += _baseline_blocks(rec)
    b += _power_blocks(rec)

    # -- cost
    b.append(("h2", "Cost beside score"))
    b.append(("p", "Parameters and FLOPs of one forward pass on one observation (torch's flop counter, "
                   "a multiply-add = 2 FLOPs) of the whole extractor; latency = median wall time of a "
                   "batch-1 forward (fp32, eval mode, no grad) on the CPU of the machine that planned "
                   "the study, measured then and recorded in study.json: compare the rows, not across "
                   "machines."))
    rows = []
    not_recorded = []
    for a in arms:
        c = rec["cost"].get(a["label"], {})
        ret = rec["metrics"]["return"]["arms"].get(a["label"], {}).get("iqm")
        surv = rec["metrics"]["survival_s"]["arms"].get(a["label"], {}).get("iqm")
        if "missing" in c:
            rows.append([a["label"], "not recorded", "not recorded", "not recorded", _est(ret, 2), _est(surv, 2)])
            not_recorded.append(f"{a['label']}: `{c['command']}`")
        elif "error" in c:
            rows.append([a["label"], "n/a", "n/a", "n/a", _est(ret, 2), _est(surv, 2)])
        else:
            rows.append([a["label"], human(c["params"]), human(c["flops"]),
                         f"{c['latency_ms']:.3f} (x{c['latency_reps']}, {c['torch_threads']} thr)",
                         _est(ret, 2), _est(surv, 2)])
    b.append(("table", ["extractor", "parameters", "FLOPs / obs", "latency ms (batch 1)",
                        "IQM return", "IQM survival s"], rows))
    if not_recorded:
        b.append(("p", "Not recorded: this study was planned before drivefx recorded costs; these "
                       "commands measure them on this machine (its observation size may differ):"))
        b.append(("list", not_recorded))

    # -- figures
    figs = rec["figures"]
    b.append(("h2", "Learning curves (paper Fig. 6 / 7)"))
    b.append(("img", figs["learning_curves"]["file"],
              "Left: training episode return (SB3's rollout/ep_rew_mean, the paper's cumulative reward "
              "during training) against environment steps. Right: deterministic evaluation return on the "
              "fixed evaluation seeds (eval_curve.csv). Each seed is linearly interpolated onto a common "
              "step grid (the steps all its seeds cover); line = mean over seeds, band = 95% percentile "
              "bootstrap CI of that mean; dashed = pretrained."))
    b.append(("h2", "Survival time and return per seed (paper Fig. 8)"))
    b.append(("img", figs["scores"]["file"],
              "Each point is one seed (mean over its evaluation episodes); box = spread over seeds; "
              "black diamond = mean over seeds with its 95% stratified-bootstrap CI."))
    media = rec["media"]
    if isinstance(media, dict):
        att = [(lbl, m) for lbl, m in media.items() if m.get("attention")]
        b.append(("h2", "Spatial attention"))
        if att:
            for lbl, m in att:
                b.append(("img", m["attention"],
                          f"{lbl}: the {len(m['sam_layers'])} SpatialAttention maps (one per SAM block) "
                          f"over three observations of evaluation race {m['episode_seed']}, trained model "
                          f"of seed {m['model_seed']} ({m['trial']}/model.zip)."))
        else:
            b.append(("p", "No extractor of this study has SpatialAttention modules (or none could be replayed)."))
        b.append(("h2", "One evaluation episode per extractor"))
        gifs = [(lbl, m) for lbl, m in media.items() if m.get("gif")]
        for lbl, m in gifs:
            g = m["gif"]
            match = m.get("matches_evaluation")
            check = ("same steps and return as in evaluation.json" if match else
                     "differs from evaluation.json (see warnings)" if match is False else "")
            b.append(("gif", g["file"],
                      f"{lbl}: race {m['episode_seed']}, model of seed {m['model_seed']}, "
                      f"{'deterministic' if m['deterministic'] else 'stochastic'}; {m['steps']} steps "
                      f"({m['survival_s']:.1f} s, ended by {m['termination_reason']}), return "
                      f"{m['return']:.2f}{'; ' + check if check else ''}. {g['frames']} frames"
                      f"{' (observation | attention overlay)' if g['attention_panel'] else ''}."))
        errs = [(lbl, m["error"]) for lbl, m in media.items() if m.get("error")]
        if errs:
            b.append(("list", [f"{lbl}: {e}" for lbl, e in errs]))
    else:
        b.append(("p", f"Attention maps and animations: {media}."))

    if rec.get("robustness"):  # drivefx robustness STUDY
        from drivefx_core.report.robustness import blocks as robustness_blocks

        b += robustness_blocks(rec["robustness"])

    # -- trials
    b.append(("h2", "Trials"))
    rows = []
    for t in rec["trials"]:
        if t["state"] == "done":
            rows.append([t["label"], str(t["seed"]), "done", str(t["episodes"]), _num(t["mean_return"], 3),
                         _num(t["mean_survival_s"], 2), _num(t["crash_rate"], 2), _num(t["off_road_rate"], 2),
                         t["folder"]])
        else:
            rows.append([t["label"], str(t["seed"]), t["state"], "-", "-", "-", "-", "-", t["folder"]])
    b.append(("table", ["extractor", "seed", "state", "episodes", "mean return", "mean survival s",
                        "crash rate", "off-road rate", "folder"], rows))
    b.append(("h3", "Failed or missing trials"))
    if rec["missing"]:
        b.append(("list", [f"{m['label']} seed {m['seed']} ({m['folder']}): {m['state']}: {m['reason']}"
                           for m in rec["missing"]]))
    else:
        b.append(("p", "None: every trial of the study finished."))

    from drivefx_core.report.diagnostics import diagnostics_blocks

    b += diagnostics_blocks(rec.get("diagnostics"))
    # -- provenance
    b.append(("h2", "Versions and commands"))
    b.append(("table", ["package", "version"], [[k, ", ".join(v)] for k, v in rec["versions"].items()]))
    if rec["notices"]:
        b.append(("p", "Notices recorded by the study:"))
        b.append(("list", rec["notices"]))
    cmds = [" ".join(str(a) for a in c.get("argv", [])) for c in rec["commands"]]
    if cmds:
        b.append(("pre", "\n".join(cmds)))
    b.append(("h2", "Method"))
    b.append(("list", [
        "Per-seed score: for each finished trial, the mean of `episode_return` and of `survival_s` "
        "(steps / policy frequency) over the `per_episode` records of its evaluation.json.",
        "Aggregates over the per-seed scores of each extractor, a (seeds x 1 task) matrix: mean "
        "(rliable.metrics.aggregate_mean), median over seeds (numpy.median; rliable's aggregate_median "
        "is a median over tasks, the mean again with one scenario) and interquartile mean, the 25% "
        "trimmed mean (rliable.metrics.aggregate_iqm).",
        f"95% confidence intervals: percentile stratified bootstrap over seeds "
        f"(rliable.library.get_interval_estimates, {rec['statistics']['reps']} resamples, "
        f"RandomState({rec['statistics']['bootstrap_seed']})); none with a single seed.",
        "Probability of improvement: rliable.metrics.probability_of_improvement (Mann-Whitney U over "
        "seed pairs / (n_x n_y), ties 1/2), CI by the stratified independent bootstrap; "
        "P(Y > X) = 1 - P(X > Y).",
        "Failed, unfinished or missing trials are left out of every number and listed above.",
    ]))
    return b


def _baseline_blocks(rec: dict[str, Any]) -> list[Block]:
    base = rec.get("baselines") or {}
    b: list[Block] = [("h2", "Baselines")]
    rows = base.get("rows") or []
    if not rows:
        b.append(("p", "No baseline was recorded for this study (see warnings)."))
        return b
    b.append(("p", "The same evaluation races as the arms. `untrained <arm>`: each trial's network at "
                   "step 0, evaluated before it learns (evaluation_untrained.json; the first point of its "
                   "learning curve). `random steering`: uniform in [-1, 1], one random stream per study "
                   "seed. `lane keeper`: a scripted controller on the simulator's true state (steer = "
                   "1.2 x heading error to the lane 5 m ahead - 0.25 x lateral offset), which follows "
                   "its lane and never overtakes: deterministic, one run. Same statistics as the arms."))
    for metric, (title, nd) in METRIC_TITLES.items():
        trs = []
        for r in rows:
            m = r["metrics"].get(metric, {})
            trs.append([r["label"], str(m.get("n_seeds", 0)), *(_est(m.get(k), nd) for k in STAT_NAMES)])
        b.append(("h3", f"{title}: baselines"))
        b.append(("table", ["baseline", "seeds", *(f"{v} [95% CI]" for v in STAT_NAMES.values())], trs))
    imp = base.get("improvement_over_untrained") or {}
    if imp:
        b.append(("h3", "Improvement over the untrained network"))
        b.append(("p", "Trained minus untrained, paired by trial seed: mean difference with a 95% "
                       "percentile bootstrap CI over seeds, and the ratio of the means."))
        trs = []
        for label, d in imp.items():
            cells = [label, str((d.get("survival_s") or {}).get("n", 0))]
            for metric, nd in (("survival_s", 2), ("return", 2)):
                v = d.get(metric) or {}
                ratio = "n/a" if v.get("ratio") is None else f"x{v['ratio']:.2f}"
                cells += [_est({"value": v.get("difference"), "ci95": v.get("ci95")}, nd), ratio]
            trs.append(cells)
        b.append(("table", ["extractor", "paired seeds", "survival s: difference [95% CI]",
                            "survival ratio", "return: difference [95% CI]", "return ratio"], trs))
    return b


def _power_blocks(rec: dict[str, Any]) -> list[Block]:
    sp = rec.get("seed_power") or {}
    metrics = sp.get("metrics") or {}
    b: list[Block] = [("h2", "Seeds needed to separate each pair")]
    pairs = [p for m in metrics.values() for p in m]
    if not pairs:
        b.append(("p", "Needs at least two arms with 2 or more finished seeds each."))
        return b
    meth = sp.get("method") or {}
    grid = meth.get("grid") or []
    b.append(("p", f"Bootstrap power from the measured per-seed scores: for n seeds per arm (n in "
                   f"{', '.join(str(n) for n in grid)}), {meth.get('outer')} studies of n seeds per arm "
                   "are drawn with replacement from the measured seeds, and power(n) is the fraction whose "
                   f"95% bootstrap CI ({meth.get('inner')} resamples) of the difference excludes 0. Seeds "
                   f"needed = smallest n with power >= {meth.get('target_power', 0.8):.0%}; "
                   f"'> {grid[-1] if grid else '?'}' = not separable within the grid. It treats the measured "
                   "seeds as the population: an order of magnitude, not a promise."))
    for metric, (title, nd) in METRIC_TITLES.items():
        trs = []
        for p in metrics.get(metric) or []:
            need = p.get("seeds_needed") or {}
            cells = [f"{p['x']} vs {p['y']}", ", ".join(str(v) for v in p["n_seeds"].values())]
            for stat in ("iqm", "mean"):
                n = need.get(stat)
                cells += [_num((p.get("difference") or {}).get(stat), nd),
                          str(n) if n is not None else f"> {grid[-1] if grid else '?'}"]
            trs.append(cells)
        if trs:
            b.append(("h3", f"{title}: seeds per arm for 80% power"))
            b.append(("table", ["pair", "measured seeds", "IQM difference", "seeds needed (IQM)",
                                "mean difference", "seeds needed (mean)"], trs))
    return b


def _seed_range(seeds: Sequence[int]) -> str:
    if not seeds:
        return "(none recorded)"
    if len(seeds) > 2 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


# -- Markdown -------------------------------------------------------------------------------


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def to_markdown(bl: Sequence[Block]) -> str:
    out: list[str] = []
    for blk in bl:
        kind = blk[0]
        if kind in ("h1", "h2", "h3"):
            out += ["#" * int(kind[1]) + " " + blk[1], ""]
        elif kind == "p":
            out += [blk[1], ""]
        elif kind == "warn":
            out += ["> **Warnings**", ">"] + [f"> - {w}" for w in blk[1]] + [""]
        elif kind == "table":
            headers, rows = blk[1], blk[2]
            out.append("| " + " | ".join(_md_cell(h) for h in headers) + " |")
            out.append("|" + "|".join("---" for _ in headers) + "|")
            out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
            out.append("")
        elif kind in ("img", "gif"):
            out += [f"![{Path(blk[1]).stem}]({blk[1]})", "", f"*{blk[2]}*", ""]
        elif kind == "list":
            out += [f"- {x}" for x in blk[1]] + [""]
        elif kind == "pre":
            out += ["```", blk[1], "```", ""]
    return "\n".join(out).rstrip() + "\n"


# -- HTML -----------------------------------------------------------------------------------

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1280px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em} h2{margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.92em}
th,td{border:1px solid #ccc;padding:.3em .6em;text-align:right} th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
.warn{background:#fff4e5;border:1px solid #f0a040;border-left:6px solid #e07000;padding:.6em 1em;margin:1em 0}
.warn li{margin:.3em 0} figure{margin:1em 0} figcaption{font-size:.9em;color:#444;max-width:1100px}
img{max-width:100%;height:auto;border:1px solid #eee} .gif img{image-rendering:pixelated}
code,pre{background:#f6f6f6;font-size:.88em} pre{padding:.6em;overflow-x:auto}
"""


def _inline(text: str) -> str:
    """Escape, then the two Markdown bits the blocks use: **bold** and `code`."""
    import re

    s = html.escape(text)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", s)


def _data_uri(path: Path) -> str | None:
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    mime = "image/gif" if path.suffix.lower() == ".gif" else "image/png"
    return f"data:{mime};base64,{base64.b64encode(raw).decode('ascii')}"


def to_html(bl: Sequence[Block], folder: Path) -> str:
    title = next((blk[1] for blk in bl if blk[0] == "h1"), "drivefx report")
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style></head><body>"]
    for blk in bl:
        kind = blk[0]
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{_inline(blk[1])}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline(blk[1])}</p>")
        elif kind == "warn":
            items = "".join(f"<li>{_inline(w)}</li>" for w in blk[1])
            out.append(f'<div class="warn"><b>Warnings</b><ul>{items}</ul></div>')
        elif kind == "table":
            head = "".join(f"<th>{html.escape(str(h))}</th>" for h in blk[1])
            rows = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>"
                           for r in blk[2])
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif kind in ("img", "gif"):
            uri = _data_uri(folder / blk[1])
            cls = ' class="gif"' if kind == "gif" else ""
            img = (f'<img src="{uri}" alt="{html.escape(Path(blk[1]).stem)}">' if uri
                   else f"<p>(missing file {html.escape(blk[1])})</p>")
            out.append(f"<figure{cls}>{img}<figcaption>{_inline(blk[2])}</figcaption></figure>")
        elif kind == "list":
            out.append("<ul>" + "".join(f"<li>{_inline(x)}</li>" for x in blk[1]) + "</ul>")
        elif kind == "pre":
            out.append(f"<pre>{html.escape(blk[1])}</pre>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_documents(rec: dict[str, Any], folder: Path) -> list[Path]:
    """Write ``index.html`` and ``report.md`` into ``folder`` (images must be there already)."""
    bl = blocks(rec)
    folder = Path(folder)
    atomic_write_text(folder / "report.md", to_markdown(bl))
    atomic_write_text(folder / "index.html", to_html(bl, folder))
    return [folder / "index.html", folder / "report.md"]


__all__ = ["blocks", "to_html", "to_markdown", "write_documents"]
