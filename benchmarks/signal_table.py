"""The signal check's numbers for every registered extractor (docs/extractors.md, "The signal check").

    python benchmarks/signal_table.py --norm auto --norm calibrate --norm freeze --norm train \
        --out benchmarks/results/signal_table

``auto`` is drivefx's default (``group`` from scratch, as every built-in arm here is):
the compact table docs/extractors.md shows gives its numbers, and whether each other
mode passes.

Frames: 64 of the ``paper`` scenario at the committed protocol's 64x64, 2.0 px/m
(``--size 150 --scaling 2.5`` for the paper's own frames); each extractor is built as
PPO builds it (:func:`drivefx_core.signalcheck.build_as_ppo`) with its default options
and the given ``norm``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--norm", action="append", default=None)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--scaling", type=float, default=2.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    import torch

    from drivefx_core.registry import get_registry
    from drivefx_core.signalcheck import (
        MIN_GRADIENT_RATIO,
        MIN_SPREAD,
        measure_signal,
        scenario_frames,
    )

    torch.set_num_threads(1)
    env = {"config": {"observation": {"observation_shape": [args.size, args.size], "scaling": args.scaling}}}
    frames = scenario_frames("paper", env, 64, 0)
    calib = scenario_frames("paper", env, 64, 1)
    rows = []
    for name in args.only or get_registry().names():
        for norm in args.norm or ["auto"]:
            t0 = time.perf_counter()
            r = measure_signal(name, frames, {"norm": norm}, calibration_frames=calib)
            rows.append({**r.to_dict(), "requested_norm": norm, "seconds": round(time.perf_counter() - t0, 2)})
            print(f"{name:32s} {norm:9s} spread act {r.spread_acting:9.3g} learn {r.spread_learning:9.3g} "
                  f"grad min {r.min_gradient_ratio:9.3g} ({r.min_gradient_layer}) first "
                  f"{r.first_layer_gradient_ratio:9.3g} {'ok' if r.passed() else 'FAIL'}", flush=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(
            {"frames": f"paper {args.size}x{args.size} {args.scaling} px/m, 64",
             "thresholds": {"min_spread": MIN_SPREAD, "min_gradient_ratio": MIN_GRADIENT_RATIO},
             "rows": rows}, indent=1))
        out.with_suffix(".md").write_text(markdown(rows))
        print(compact(rows))


def markdown(rows: list[dict]) -> str:
    """The table docs/extractors.md shows."""
    lines = ["| extractor | norm | spread acting | spread learning | feature scale | "
             "min gradient/weight (layer) | first layer | passes |",
             "|---|---|---:|---:|---:|---|---:|---|"]
    for r in rows:
        norm = r["norm"] if r.get("requested_norm", r["norm"]) == r["norm"] else f"{r['requested_norm']} ({r['norm']})"
        lines.append(f"| {r['extractor']} | {norm} | {r['spread_acting']:.3g} | {r['spread_learning']:.3g} | "
                     f"{r['feature_scale']:.2g} | {r['min_gradient_ratio']:.2g} ({r['min_gradient_layer']}) | "
                     f"{r['first_layer_gradient_ratio']:.2g} | {'yes' if r['passed'] else '**no**'} |")
    return "\n".join(lines) + "\n"


def _passes(r: dict) -> str:
    """``pass``, and for ``norm=train`` how many rollouts act blind before the statistics follow."""
    from drivefx_core.signalcheck import MIN_FEATURE_SCALE, MIN_SPREAD

    first = r.get("feature_scale_first_rollout"), r.get("spread_first_rollout")
    if None in first or (first[0] >= MIN_FEATURE_SCALE and first[1] >= MIN_SPREAD):
        return "pass"
    n = r.get("blind_updates")
    return f"pass (first {n} rollout{'s' if n != 1 else ''} blind)"


def compact(rows: list[dict]) -> str:
    """One row per extractor: the default's (``auto``) numbers, and whether each other mode passes."""
    by = {}
    for r in rows:
        # measure_signal reports the concrete mode; the rows are keyed by the requested one
        by.setdefault(r["extractor"], {})[r.get("requested_norm", r["norm"])] = r
    modes = [m for m in ("calibrate", "freeze", "group", "train") if any(m in v for v in by.values())]
    lines = ["| extractor | spread | feature scale | min gradient/weight | " + " | ".join(modes) + " |",
             "|---|---:|---:|---:|" + "---|" * len(modes)]
    for name, m in by.items():
        d = m.get("auto") or next(iter(m.values()))
        cells = []
        for mode in modes:
            r = m.get(mode)
            cells.append("-" if r is None else (_passes(r) if r["passed"] else
                         f"**fails** ({r['feature_scale']:.1g} scale, {r['min_gradient_ratio']:.1g} grad)"))
        lines.append(f"| {name} | {min(d['spread_acting'], d['spread_learning']):.2g} | {d['feature_scale']:.2g} | "
                     f"{d['min_gradient_ratio']:.2g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
