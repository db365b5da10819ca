"""What one rollout step costs beyond the env itself: VecEnv plumbing, the policy forward, the buffer.

For the paper scenario at 150x150 (random steering, resets included), measured
in this process, one after another:

* ``env``: the scenario's env stepped in this process (``DummyVecEnv``, 1 env);
* ``subproc``: ``SubprocVecEnv`` with ``--envs`` workers, one vectorised step;
* ``plumbing``: the same ``SubprocVecEnv`` with a stand-in env of the same
  spaces that does no work (it returns a fixed frame), so its step is the
  pipes, pickling and observation copies alone;
* per extractor, with its speed options (``auto`` decided as a study would):
  ``forward``, the policy's action choice at batch ``--envs`` as SB3's
  ``collect_rollouts`` makes it (``obs_as_tensor``, ``policy(obs)`` under
  ``no_grad``, actions to numpy); ``collect``, SB3's real
  ``collect_rollouts`` of ``--steps`` vectorised steps with ``SubprocVecEnv``;
  and ``rest`` = collect - subproc - forward per step (buffer add, callbacks,
  bookkeeping); and ``collect`` again with
  :class:`~drivefx_core.castcache.RolloutCastCache`, as a trial runs it,
  alternated with the plain one.

    python benchmarks/profile_rollout.py --out benchmarks/results/profile_rollout

Writes ``OUT.json`` and ``OUT.md``. Ratios inside one run only: the machine may
be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from ratio_helpers import ImageSpaceEnv  # noqa: E402

from drivefx_core import policy_kwargs  # noqa: E402
from drivefx_core.allocator import apply_allocator  # noqa: E402
from drivefx_core.castcache import RolloutCastCache  # noqa: E402
from drivefx_core.measure.bench import env_step_fn, make_bench_vec_env  # noqa: E402
from drivefx_core.options import PAPER_OBS_SHAPE  # noqa: E402
from drivefx_core.speed import policy_speed_kwargs, resolve_speed  # noqa: E402

EXTRACTORS = ["sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18", "nature_cnn"]


class StillEnv(ImageSpaceEnv):
    """The paper's spaces, no work: every step returns the same frame and never ends."""

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.uint8), 0.0, False, False, {}


def ms_per_step(venv, steps: int, repeats: int) -> list[float]:
    """Milliseconds per vectorised step of ``venv`` (random steering), each repetition."""
    venv.reset()
    fn = env_step_fn(venv, steps)
    fn()  # warm-up: first renders, worker start
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) / steps * 1e3)
    return out


def forward_ms(model, n_envs: int, repeats: int, calls: int = 20) -> list[float]:
    """SB3's action choice in ``collect_rollouts`` at batch ``n_envs``, ms per call."""
    import torch
    from stable_baselines3.common.utils import obs_as_tensor

    obs = np.random.default_rng(0).integers(0, 256, (n_envs, *PAPER_OBS_SHAPE), dtype=np.uint8)
    policy = model.policy
    policy.set_training_mode(False)

    def once() -> None:
        with torch.no_grad():
            actions, _, _ = policy(obs_as_tensor(obs, model.device))
        actions.cpu().numpy()

    for _ in range(3):
        once()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            once()
        out.append((time.perf_counter() - t) / calls * 1e3)
    return out


def collect_ms(model, steps: int, repeats: int) -> dict[str, list[float]]:
    """SB3's real ``collect_rollouts`` for ``steps`` vectorised steps, ms per step, without and with
    :class:`~drivefx_core.castcache.RolloutCastCache` (what a trial uses), alternated."""
    from stable_baselines3.common.callbacks import CallbackList

    # SB3's private set-up of learn() (env reset, buffers): collect_rollouts needs it, and
    # calling learn() itself would add an update to what is timed
    model._setup_learn(total_timesteps=10**9, callback=None, reset_num_timesteps=True)
    sides = {"plain": CallbackList([]), "cast_cache": CallbackList([RolloutCastCache()])}
    for cb in sides.values():
        cb.init_callback(model)
    out: dict[str, list[float]] = {k: [] for k in sides}
    for r in range(repeats + 1):
        for k in (list(sides) if r % 2 == 0 else list(reversed(sides))):
            t = time.perf_counter()
            model.collect_rollouts(model.env, sides[k], model.rollout_buffer, n_rollout_steps=steps)
            if r:  # the first round is a warm-up
                out[k].append((time.perf_counter() - t) / steps * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--extractors", default=",".join(EXTRACTORS))
    p.add_argument("--envs", type=int, default=os.cpu_count() or 2)
    p.add_argument("--steps", type=int, default=64, help="vectorised steps per repetition (default 64)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "profile_rollout"))
    args = p.parse_args(argv)
    apply_allocator("keep")  # as a trial does
    n = args.envs
    result: dict[str, Any] = {
        "command": " ".join(["python", "benchmarks/profile_rollout.py", *(argv if argv is not None else sys.argv[1:])]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "platform": platform.platform(), "envs": n,
        "steps": args.steps, "load_average_start": list(os.getloadavg())}
    one = make_bench_vec_env("paper", 1)
    result["env_ms"] = ms_per_step(one, args.steps, args.repeats)
    one.close()
    sub = make_bench_vec_env("paper", n)
    result["subproc_ms"] = ms_per_step(sub, args.steps, args.repeats)
    sub.close()
    still = SubprocVecEnv([StillEnv for _ in range(n)])
    result["plumbing_ms"] = ms_per_step(still, args.steps, args.repeats)
    still.close()
    print(f"env {statistics.median(result['env_ms']):.2f} ms/step, SubprocVecEnv x{n} "
          f"{statistics.median(result['subproc_ms']):.2f} ms, plumbing {statistics.median(result['plumbing_ms']):.2f} ms",
          flush=True)
    result["rows"] = []
    for name in args.extractors.split(","):
        s = resolve_speed(name, PAPER_OBS_SHAPE, "auto", "auto", "cpu", fused_adam="auto")
        venv = make_bench_vec_env("paper", n)
        try:
            model = PPO("CnnPolicy", venv, n_steps=args.steps, device="cpu", seed=0, verbose=0,
                        policy_kwargs=policy_kwargs(name, **policy_speed_kwargs(s)))
            collect = collect_ms(model, args.steps, args.repeats)
            row = {"extractor": name, "speed": s["label"], "forward_ms": forward_ms(model, n, args.repeats),
                   "collect_ms": collect["plain"], "collect_cast_cache_ms": collect["cast_cache"]}
        finally:
            venv.close()
        result["rows"].append(row)
        print(f"{name} ({s['label']}): forward {statistics.median(row['forward_ms']):.2f} ms, collect "
              f"{statistics.median(row['collect_ms']):.2f} ms/step, with the cast cache "
              f"{statistics.median(row['collect_cast_cache_ms']):.2f}", flush=True)
    result["load_average_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    out.with_suffix(".md").write_text(markdown(result), encoding="utf-8")
    print(markdown(result))
    return 0


def markdown(r: dict[str, Any]) -> str:
    med = statistics.median
    env, sub, plumb = med(r["env_ms"]), med(r["subproc_ms"]), med(r["plumbing_ms"])
    lines = [f"# One rollout step, {r['envs']} envs (`SubprocVecEnv`), paper scenario 150x150", "",
             f"`{r['command']}`, {r['started']}; load average {r['load_average_start'][0]:.2f} -> "
             f"{r['load_average_end'][0]:.2f}. Medians of {len(r['env_ms'])} repetitions of {r['steps']} steps.", "",
             f"* one env in this process: {env:.2f} ms per env step",
             f"* `SubprocVecEnv` x{r['envs']}: {sub:.2f} ms per vectorised step ({r['envs']} env steps)",
             f"* of which plumbing (same `SubprocVecEnv`, an env that does no work): {plumb:.2f} ms "
             f"({plumb / sub:.0%})", "",
             "| extractor | speed options | policy forward ms (batch "
             f"{r['envs']}) | collect_rollouts ms/step | env share | plumbing share | forward share | rest |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    cached = []
    for row in r["rows"]:
        fwd, col = med(row["forward_ms"]), med(row["collect_ms"])
        rest = col - sub - fwd
        lines.append(f"| {row['extractor']} | {row['speed']} | {fwd:.2f} | {col:.2f} | {(sub - plumb) / col:.0%} | "
                     f"{plumb / col:.0%} | {fwd / col:.0%} | {rest / col:.0%} |")
        if "collect_cast_cache_ms" in row:
            cc = med(row["collect_cast_cache_ms"])
            cached.append(f"| {row['extractor']} | {row['speed']} | {col:.2f} | {cc:.2f} | {col / cc:.2f}x |")
    if cached:
        lines += ["", "`collect_rollouts` without and with `RolloutCastCache` (bf16 weight casts once per "
                  "rollout; what a trial uses), alternated in the same process, ms per step:", "",
                  "| extractor | speed options | plain | cast cache | ratio |", "|---|---|---:|---:|---:|", *cached]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
