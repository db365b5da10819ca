"""The BatchNorm ablation's table (docs/extractors.md, "The ablation that chose the default").

Reads the ablation's study folders (``benchmarks/run_bn_ablation.sh``: one per mode and
extractor) and, for ``freeze``, the committed study's own arm restricted to the same
seeds (for ``group`` without its own folder: the correction study's arm,
``benchmarks/run_study_fix.sh``, which is the same trials), and prints per (extractor, mode): finished seeds, final survival and return
(mean over seeds of each seed's 10 races, with a 95% stratified-bootstrap CI over seeds,
rliable as in every drivefx report), the step-0 signal check, and SB3's explained
variance and approx KL over the last 10 updates. Unfinished trials are listed, never
averaged in.

    python benchmarks/bn_ablation_table.py --studies /work/studies --committed results/paper-cpu-freeze \
        --out benchmarks/results/bn_ablation

``freeze`` is the study as first committed, under the old default: since the correction
(``benchmarks/finish_issue24.sh``) replaced results/paper-cpu, it is committed beside it as
``results/paper-cpu-freeze``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
from pathlib import Path

MODES = ("freeze", "train", "group", "calibrate")
EXTRACTORS = ("mobilenet_v3_small", "resnet18")


def _arm(study: Path, extractor: str, seeds: set[int] | None):
    from drivefx_core.report.data import load_study

    data = load_study(study)
    for arm in data.arms:
        if arm.extractor == extractor and not arm.pretrained:
            if seeds is not None:
                arm = dataclasses.replace(arm, trials=[t for t in arm.trials if t.seed in seeds])
            return arm
    return None


def _end(rows: list[dict], key: str, tail: int = 10) -> float | None:
    vals = []
    for r in rows[-tail:]:
        with contextlib.suppress(KeyError, TypeError, ValueError):
            vals.append(float(r[key]))
    return sum(vals) / len(vals) if vals else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--studies", default="/work/studies", help="folder of bn-<mode>-<extractor> studies")
    ap.add_argument("--committed", default="results/paper-cpu-freeze",
                    help="the study whose arms are 'freeze'")
    ap.add_argument("--fix", default="/work/studies/paper-cpu-fix",
                    help="the correction study (group arms without a bn-group-<extractor> folder)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per mode (0..K-1)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from drivefx_core.report.data import read_csv_rows
    from drivefx_core.report.stats import metric_stats
    from drivefx_core.trialfolder import PROGRESS_FILE

    rows = []
    for extractor in EXTRACTORS:
        seeds = set(range(args.seeds if extractor == "mobilenet_v3_small" else 1))
        for mode in MODES:
            study = Path(args.committed) if mode == "freeze" else Path(args.studies) / f"bn-{mode}-{extractor}"
            if mode == "group" and not (study / "study.json").is_file():
                study = Path(args.fix)
            arm = _arm(study, extractor, seeds) if (study / "study.json").is_file() else None
            if arm is None:
                rows.append({"extractor": extractor, "norm": mode, "seeds_done": [], "pending": sorted(seeds)})
                continue
            arm = dataclasses.replace(arm, label=f"{extractor} {mode}")
            done = arm.done
            row = {"extractor": extractor, "norm": mode, "study": str(study),
                   "seeds_done": sorted(t.seed for t in done),
                   "pending": sorted(seeds - {t.seed for t in done})}
            if done:
                stats = metric_stats([arm], reps=2000, seed=0)
                for metric in ("survival_s", "return"):
                    a = stats[metric].arms[arm.label]
                    row[metric] = {"mean": a.estimates["mean"].value,
                                   "ci95": list(a.estimates["mean"].ci) if a.estimates["mean"].ci else None,
                                   "per_seed": {str(k): v for k, v in sorted(a.per_seed.items())}}
                sig = [t.status.get("signal") for t in done if isinstance(t.status.get("signal"), dict)]
                row["signal_passed"] = all(s.get("passed") for s in sig) if sig else None
                ppo = [read_csv_rows(Path(t.folder) / PROGRESS_FILE) for t in done]
                for key, name in (("train/explained_variance", "explained_variance_end"),
                                  ("train/approx_kl", "approx_kl_end")):
                    vals = [v for v in (_end(p, key) for p in ppo) if v is not None]
                    row[name] = sum(vals) / len(vals) if vals else None
            rows.append(row)

    def est(r, m):
        e = r.get(m)
        if not e:
            return "-"
        ci = e["ci95"]
        return f"{e['mean']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")

    lines = ["| extractor | norm | seeds done | survival s, mean [95% CI] | return, mean [95% CI] | "
             "signal at step 0 | explained variance, last 10 updates | approx KL, last 10 |",
             "|---|---|---|---|---|---|---:|---:|"]
    for r in rows:
        sig = {True: "passes", False: "**fails**", None: "not recorded"}[r.get("signal_passed")]
        if not r["seeds_done"]:
            sig = "-"
        def fmt(v):
            return ("-" if v is None else f"{v:.3g}")
        done = ", ".join(map(str, r["seeds_done"])) or "none"
        if r["pending"]:
            done += f" (pending {', '.join(map(str, r['pending']))})"
        lines.append(f"| {r['extractor']} | `{r['norm']}` | {done} | {est(r, 'survival_s')} | {est(r, 'return')} | "
                     f"{sig} | {fmt(r.get('explained_variance_end'))} | {fmt(r.get('approx_kl_end'))} |")
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
        out.with_suffix(".md").write_text(table)


if __name__ == "__main__":
    main()
