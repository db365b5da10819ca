"""Where a ``paper`` env step goes: wall time per part, and a cProfile (issue #25).

Random steering (uniform in [-1, 1], resets included, as bench_ratios' section g),
one env in this process. Prints steps/s and the wall time per step of the
simulation, the observation (road painting and vehicles separately), resets,
reward and ``info``, then the cProfile of ``--profile-steps`` steps (cumulative
and own time).

    python benchmarks/profile_env.py --shape 64 --scaling 2.0            # the committed protocol
    python benchmarks/profile_env.py --shape 150 --scaling 2.5 --backend highway

Parts are nested (a reset observes; the observation holds the painting and the
vehicles), so the shares do not add up to 100 %. A shared machine moves the
absolute numbers: compare parts of one run.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import pstats
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _timed(owner: Any, name: str, key: str, totals: collections.Counter) -> None:
    inner = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shape", type=int, default=64, help="observation side in px (default 64)")
    p.add_argument("--scaling", type=float, default=2.0, help="px per m (default 2.0)")
    p.add_argument("--backend", default="native", choices=("native", "highway", "stock"),
                   help="stock: highway-env's code throughout (no fast drawing or look-ups)")
    p.add_argument("--steps", type=int, default=1000, help="timed steps (default 1000)")
    p.add_argument("--profile-steps", type=int, default=500, help="cProfiled steps (0: none)")
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args(argv)

    import numpy as np

    from drivefx_core.scenarios import fast_render, make_env

    config: dict[str, Any] = {"observation": {"observation_shape": [args.shape, args.shape],
                                              "scaling": args.scaling}}
    if args.backend == "stock":
        config.update(backend="highway", fast_render=False, fast_lanes=False)
    else:
        config["backend"] = args.backend
    env = make_env("paper", config=config)
    u = env.unwrapped
    totals: collections.Counter = collections.Counter()
    for owner, name, key in ((type(u), "_simulate", "simulation"),
                             (type(u.observation_type), "observe", "observation"),
                             (type(u), "reset", "reset"), (type(u), "_reward", "reward"),
                             (type(u), "_info", "info")):
        _timed(owner, name, key, totals)
    if args.backend != "stock":
        _timed(fast_render.FastEnvViewer, "paint_road", "  road painting", totals)
        if hasattr(fast_render, "display_traffic"):  # memoised sprites (older code: stock's)
            _timed(fast_render, "display_traffic", "  vehicles", totals)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run(n: int) -> int:
        resets = 0
        for _ in range(n):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, (1,)).astype(np.float32))
            if term or trunc:
                env.reset()
                resets += 1
        return resets

    run(50)
    totals.clear()
    t0 = time.perf_counter()
    resets = run(args.steps)
    total = time.perf_counter() - t0
    print(f"paper {args.shape}x{args.shape} at {args.scaling} px/m, backend {args.backend}: "
          f"{args.steps / total:.0f} steps/s ({1e3 * total / args.steps:.2f} ms a step, "
          f"{resets} resets in {args.steps} steps)")
    for key in ("simulation", "observation", "  road painting", "  vehicles", "reset", "reward", "info"):
        if key in totals:
            v = totals[key]
            print(f"  {key:16s} {1e3 * v / args.steps:6.3f} ms a step  {v / total:4.0%}")
    if args.profile_steps:
        prof = cProfile.Profile()
        prof.enable()
        run(args.profile_steps)
        prof.disable()
        stats = pstats.Stats(prof)
        stats.sort_stats("cumulative").print_stats(args.top)
        stats.sort_stats("tottime").print_stats(args.top)
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
