"""Pilot: survival of each arm's untrained policy (PPO at step 0) on the paper task.

Measures, for the protocol choice of docs/reproducing-the-paper.md, how long the
policy a trial starts from survives, per frame size, on the fixed evaluation
seeds 1_000_000.. (the same seeds every study uses).

    SDL_VIDEODRIVER=offscreen .venv/bin/python benchmarks/pilots/untrained.py \
        --size 64 --duration 30 --episodes 10 nature_cnn sam_msnet
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from stable_baselines3 import PPO

import drivefx_core
from drivefx_core.evaluation import evaluate
from drivefx_core.scenarios import make_vec_env


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("extractors", nargs="+")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--scaling", type=float, default=None, help="px per m (default: 2.5 * size / 150)")
    ap.add_argument("--duration", type=float, default=30)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=1, help="network init seeds per arm")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scaling = args.scaling or 2.5 * args.size / 150
    config = {
        "duration": args.duration,
        "observation": {"observation_shape": [args.size, args.size], "scaling": scaling},
    }
    rows = []
    for name in args.extractors:
        for seed in range(args.seeds):
            venv = make_vec_env("paper", n_envs=1, seed=seed, config=config)
            kw = drivefx_core.policy_kwargs(name, obs_shape=(1, args.size, args.size))
            model = PPO("CnnPolicy", venv, policy_kwargs=kw, seed=seed, device="cpu")
            t0 = time.perf_counter()
            ev = evaluate(model, "paper", args.episodes, env_options={"config": config})
            surv = [e.survival_s for e in ev.episodes]
            row = {
                "extractor": name,
                "init_seed": seed,
                "size": args.size,
                "scaling": scaling,
                "mean_survival_s": sum(surv) / len(surv),
                "survival_s": surv,
                "reasons": [e.termination_reason for e in ev.episodes],
                "mean_return": ev.mean_return,
                "eval_s": time.perf_counter() - t0,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            venv.close()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
