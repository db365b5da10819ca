"""Env steps/s of a scenario with stock vs fast rendering, interleaved in one process.

    .venv/bin/python benchmarks/bench_render.py                 # paper, 8 rounds x 300 steps
    .venv/bin/python benchmarks/bench_render.py --scenario all --rounds 6 --steps 200

Both envs run in the same process on the same seeds and the same random
steering (uniform in the action box), episodes reset when they end (resets are
counted in the time). Rounds alternate which env goes first; the report gives
the median steps/s of each and the median of the per-round ratios fast/stock,
which is robust to a noisy, shared machine. Single process, one env each.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _block(env, rng: np.random.Generator, steps: int) -> float:
    """Steps/s over ``steps`` random-steering steps, resets included."""
    shape = env.action_space.shape
    start = time.perf_counter()
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def bench(name: str, rounds: int, steps: int, seed: int) -> dict:
    from drivefx_core.scenarios import make_env

    envs = {
        "stock": make_env(name, seed=seed, config={"fast_render": False}),
        "fast": make_env(name, seed=seed, config={"fast_render": True}),
    }
    rngs = {key: np.random.default_rng(seed) for key in envs}
    for key, env in envs.items():  # warm-up (imports, first road build)
        env.reset()
        _block(env, rngs[key], 20)
    rates: dict[str, list[float]] = {"stock": [], "fast": []}
    ratios = []
    for r in range(rounds):
        order = ("stock", "fast") if r % 2 == 0 else ("fast", "stock")
        result = {key: _block(envs[key], rngs[key], steps) for key in order}
        for key in envs:
            rates[key].append(result[key])
        ratios.append(result["fast"] / result["stock"])
    for env in envs.values():
        env.close()
    return {
        "scenario": name,
        "stock": statistics.median(rates["stock"]),
        "fast": statistics.median(rates["fast"]),
        "ratio": statistics.median(ratios),
        "ratio_min": min(ratios),
        "ratio_max": max(ratios),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper", help="a scenario name, or 'all'")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps per env per round")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from drivefx_core.scenarios import list_scenarios

    names = [s.name for s in list_scenarios()] if args.scenario == "all" else [args.scenario]
    print(f"{'scenario':<14}{'stock steps/s':>15}{'fast steps/s':>14}{'fast/stock':>12}  (min-max)")
    for name in names:
        row = bench(name, args.rounds, args.steps, args.seed)
        print(
            f"{row['scenario']:<14}{row['stock']:>15.1f}{row['fast']:>14.1f}{row['ratio']:>11.2f}x"
            f"  ({row['ratio_min']:.2f}-{row['ratio_max']:.2f})",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
