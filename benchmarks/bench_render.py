"""Env steps/s of a scenario, stock highway-env code vs drivefx's fast paths, in one process.

    .venv/bin/python benchmarks/bench_render.py                 # paper, 8 rounds x 300 steps
    .venv/bin/python benchmarks/bench_render.py --scenario all --rounds 6 --steps 200 --parts

"stock" runs the drivefx scenario with stock drawing and stock lane look-ups
(``fast_render`` and ``fast_lanes`` off), "fast" with both on (the default).
``--parts`` adds one env per fast path alone (``fast_render`` only,
``fast_lanes`` only).

Both envs run in the same process on the same seeds and the same random
steering (uniform in the action box), episodes reset when they end (resets are
counted in the time). Rounds alternate which env goes first; the report gives
the median steps/s of each and the median of the per-round ratios fast/stock,
which is robust to a noisy, shared machine. Single process, one env each.
``--ceiling`` adds an env that draws nothing during steps (stock
conversion of a blank surface, as with SDL's dummy driver; resets still draw,
so the black-frame guard passes): the most any drawing speed-up can give.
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


def _no_drawing(env) -> None:
    env.unwrapped.observation_type.viewer.enabled = False  # a new viewer comes with each reset


def _block(env, rng: np.random.Generator, steps: int, after_reset=None) -> float:
    """Steps/s over ``steps`` random-steering steps, resets included."""
    shape = env.action_space.shape
    start = time.perf_counter()
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
            if after_reset is not None:
                after_reset(env)
    return steps / (time.perf_counter() - start)


#: env config of each variant: (fast_render, fast_lanes)
VARIANTS = {
    "stock": (False, False),
    "fast": (True, True),
    "fast_render": (True, False),
    "fast_lanes": (False, True),
    "nodraw": (False, False),
}


def bench(name: str, rounds: int, steps: int, seed: int, ceiling: bool = False,
          parts: bool = False) -> dict:
    from drivefx_core.scenarios import make_env

    keys = ["stock", "fast"] + (["fast_render", "fast_lanes"] if parts else [])
    keys += ["nodraw"] if ceiling else []
    envs = {
        key: make_env(name, seed=seed, config={"fast_render": VARIANTS[key][0],
                                                "fast_lanes": VARIANTS[key][1]})
        for key in keys
    }
    hooks = {"nodraw": _no_drawing}
    rngs = {key: np.random.default_rng(seed) for key in envs}
    for key, env in envs.items():  # warm-up (imports, first road build)
        env.reset()
        if key in hooks:
            hooks[key](env)
        _block(env, rngs[key], 20, hooks.get(key))
    rates: dict[str, list[float]] = {key: [] for key in envs}
    ratios: dict[str, list[float]] = {key: [] for key in envs if key != "stock"}
    for r in range(rounds):
        order = keys if r % 2 == 0 else keys[::-1]
        result = {key: _block(envs[key], rngs[key], steps, hooks.get(key)) for key in order}
        for key in envs:
            rates[key].append(result[key])
        for key in ratios:
            ratios[key].append(result[key] / result["stock"])
    for env in envs.values():
        env.close()
    row = {"scenario": name}
    for key in envs:
        row[key] = statistics.median(rates[key])
    for key, values in ratios.items():
        row[f"{key}_ratio"] = statistics.median(values)
        row[f"{key}_ratio_range"] = (min(values), max(values))
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper", help="a scenario name, or 'all'")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps per env per round")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--ceiling", action="store_true", help="also time an env that draws nothing"
    )
    parser.add_argument(
        "--parts", action="store_true", help="also time each fast path alone"
    )
    args = parser.parse_args(argv)
    from drivefx_core.scenarios import list_scenarios

    names = [s.name for s in list_scenarios()] if args.scenario == "all" else [args.scenario]
    others = ["fast"] + (["fast_render", "fast_lanes"] if args.parts else [])
    others += ["nodraw"] if args.ceiling else []
    print(f"{args.rounds} rounds x {args.steps} steps per env, medians; "
          "ratios: median of per-round ratios to stock (min-max)")
    print(f"{'scenario':<14}{'stock':>9}" + "".join(f"{k:>30}" for k in others))
    for name in names:
        row = bench(name, args.rounds, args.steps, args.seed, args.ceiling, args.parts)
        line = f"{row['scenario']:<14}{row['stock']:>9.1f}"
        for k in others:
            lo, hi = row[f"{k}_ratio_range"]
            line += f"{row[k]:>9.1f} {row[f'{k}_ratio']:.2f}x ({lo:.2f}-{hi:.2f})".rjust(30)
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
