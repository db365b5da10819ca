"""What the untrained features tell about where the car is (docs/results.md, the squeezenet1_1 finding).

A steering policy needs the ego's lateral offset from its lane centre and its heading
relative to the lane. This probe plays ``paper`` at the committed protocol's 64x64 and
2.0 px/m with random steering in [-0.3, 0.3] (env seeds from 4,000,000: apart from
training, evaluation and the signal check's frames), records each frame with those
two true quantities, builds each arm as PPO builds it (its default norm, fp32,
torch seeds 0..K-1) and fits a ridge regression from the 256 acting-mode features
to each quantity on the first two thirds of the episodes (its penalty chosen by
4-fold cross-validation over those episodes), scored (R^2) on the last third. A reference row fits the same regression on the frame itself average-pooled
to 16x16 (256 numbers).

    python benchmarks/probe_state.py --out benchmarks/results/probe_state

A low R^2 for an arm's untrained features means the position reaches its heads only
after its convolutions have learned to encode it; nothing here trains.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

ARMS = ("sam_msnet", "nature_cnn", "squeezenet1_1", "mobilenet_v3_small", "resnet18")
SEED_BASE = 4_000_000
TARGETS = ("lateral_offset_m", "heading_error_rad")


def collect(n: int, env_config: dict) -> tuple:
    """``n`` frames, their true lateral offset and heading error, and each frame's episode."""
    import numpy as np

    from drivefx_core.scenarios.make import make_env

    env = make_env("paper", config=env_config)
    rng = np.random.default_rng(SEED_BASE)
    frames, ys, episodes = [], [], []
    episode = 0
    obs, _ = env.reset(seed=SEED_BASE + episode)
    while len(frames) < n:
        ego = env.unwrapped.vehicle
        lane = ego.lane
        s, lateral = lane.local_coordinates(ego.position)
        heading = (ego.heading - lane.heading_at(s) + np.pi) % (2 * np.pi) - np.pi
        frames.append(np.array(obs, copy=True))
        ys.append((float(lateral), float(heading)))
        episodes.append(episode)
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-0.3, 0.3, size=(1,)).astype(np.float32))
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=SEED_BASE + episode)
    env.close()
    return np.stack(frames), np.array(ys), np.array(episodes)


def ridge_r2(x_train, y_train, x_test, y_test, alpha: float = 1.0) -> list[float]:
    """Test R^2 of a ridge regression (features standardised on the training frames)."""
    import numpy as np

    mu, sd = x_train.mean(0), x_train.std(0) + 1e-8
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    ym = y_train.mean(0)
    w = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ (y_train - ym))
    pred = b @ w + ym
    return [float(1 - ((y_test[:, j] - pred[:, j]) ** 2).sum() / ((y_test[:, j] - y_test[:, j].mean()) ** 2).sum())
            for j in range(y_test.shape[1])]


ALPHAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


def probe(x, y, episodes, split: int) -> tuple[list[float], float]:
    """Test R^2 per target, with the ridge penalty chosen by 4-fold cross-validation over the
    training episodes (folds of whole episodes), and that penalty."""
    import numpy as np

    train_eps = np.unique(episodes[:split])
    folds = np.array_split(train_eps, 4)

    def cv(alpha: float) -> float:
        scores = []
        for fold in folds:
            held = np.isin(episodes[:split], fold)
            scores.append(np.mean(ridge_r2(x[:split][~held], y[:split][~held], x[:split][held],
                                           y[:split][held], alpha)))
        return float(np.mean(scores))

    best = max(ALPHAS, key=cv)
    return ridge_r2(x[:split], y[:split], x[split:], y[split:], best), best


def markdown(rows: list[dict]) -> str:
    """The table: median over init seeds (one seed's ridge fit can be thrown far below 0 by a
    few test frames), with the smallest and largest."""
    import numpy as np

    lines = ["| features | init seeds | lateral offset R^2, median [min, max] | "
             "heading error R^2, median [min, max] |", "|---|---|---|---|"]
    for r in rows:
        cells = [f"{np.median(r[t]):.2f} [{min(r[t]):.2f}, {max(r[t]):.2f}]" if len(r[t]) > 1 else f"{r[t][0]:.2f}"
                 for t in TARGETS]
        lines.append(f"| {r['arm']} | {r['seeds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1536)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--arms", nargs="*", default=list(ARMS))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    import gymnasium as gym
    import numpy as np
    import torch

    from drivefx_core.signalcheck import build_as_ppo

    torch.set_num_threads(1)
    env_config = {"duration": 30, "observation": {"observation_shape": [64, 64], "scaling": 2.0}}
    t0 = time.perf_counter()
    frames, y, episodes = collect(args.frames, env_config)
    split = int(np.searchsorted(episodes, episodes[int(len(episodes) * 2 / 3)]))  # whole episodes apart
    print(f"{len(frames)} frames, {episodes[-1] + 1} episodes, train {split} / test {len(frames) - split}; "
          f"lateral offset sd {y[:, 0].std():.2f} m, heading error sd {y[:, 1].std():.3f} rad "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    x = torch.as_tensor(frames).float() / 255.0
    rows = []
    pooled = torch.nn.functional.adaptive_avg_pool2d(x, 16).flatten(1).numpy()
    r2, alpha = probe(pooled, y, episodes, split)
    rows.append({"arm": "frame pooled to 16x16", "seeds": 1, "alphas": [alpha],
                 **{t: [v] for t, v in zip(TARGETS, r2, strict=True)}})
    space = gym.spaces.Box(0, 255, tuple(frames.shape[1:]), np.uint8)
    for arm in args.arms:
        per: dict[str, list[float]] = {t: [] for t in TARGETS}
        alphas = []
        for seed in range(args.seeds):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                policy = build_as_ppo(arm, space, {"precision": "fp32"})
            policy.set_training_mode(False)
            with torch.no_grad():
                f = torch.cat([policy.features_extractor(x[i:i + 256]) for i in range(0, len(x), 256)]).float().numpy()
            r2, alpha = probe(f, y, episodes, split)
            alphas.append(alpha)
            for t, v in zip(TARGETS, r2, strict=True):
                per[t].append(v)
        rows.append({"arm": arm, "seeds": args.seeds, "alphas": alphas, **per})
        print(arm, {t: [round(v, 3) for v in per[t]] for t in TARGETS}, flush=True)
    table = markdown(rows)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"frames": len(frames), "episodes": int(episodes[-1] + 1), "train_frames": split,
                "alphas_tried": ALPHAS, "env_config": env_config, "seed_base": SEED_BASE}
        out.with_suffix(".json").write_text(json.dumps({**meta, "rows": rows}, indent=1))
        out.with_suffix(".md").write_text(f"`python benchmarks/probe_state.py --out {args.out}`\n\n" + table)


if __name__ == "__main__":
    main()
