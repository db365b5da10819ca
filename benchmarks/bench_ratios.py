#!/usr/bin/env python
"""Speed ratios of drivefx against plain baselines, all measured in this one run.

    .venv/bin/python benchmarks/bench_ratios.py [--quick] [--device auto] [--out FILE]

Every ratio compares two things timed in the same process, round-robin
(A B B A ...), after a warm-up, as the median of the repetitions: on a shared,
noisy machine only such ratios mean anything. Sections:

(a) harness overhead (7 alternated runs per side; ``--harness-repeats``): drivefx's PPO loop (``drivefx_core.trial.run_trial``:
    callbacks, checkpoints, CSV + TensorBoard logs) against a bare SB3 script
    with the same extractor, PPO settings, seeds and env (same computation);
    and PPO's update with drivefx's ``nature_cnn`` (``DrivefxExtractor``)
    against the same update with SB3's own ``NatureCNN``.
(b) speed options: SB3's real ``PPO.train()`` on a filled rollout buffer, per
    extractor, with SB3 defaults (fp32, NCHW) against ``precision="auto",
    channels_last="auto"`` as decided by drivefx's calibration in this run.
    Each extractor runs in a fresh process (``--in-process``: all in this one),
    both sides interleaved there.
(c) env (5 alternated repetitions per side; ``--env-repeats``): the paper scenario's steps/s
    against stock highway-env racetrack-v1
    with the same config (GrayscaleObservation 150x150, same scaling, weights,
    actions and opponents), random steering, 1 env and SubprocVecEnv.
    With ``--omp-passive``, also the same with ``OMP_WAIT_POLICY=PASSIVE``
    added: OpenMP reads it once when torch loads, so SB3 defaults and drivefx's
    settings then each run in fresh processes, alternated.
    ``--compile`` adds the speed options + ``torch.compile``.
(d) end to end: ``PPO.learn`` steps/s of the paper's compare (its four
    extractors) with SB3 defaults (1 env, fp32) against the speed options and
    ``SubprocVecEnv`` with one env per core (plus ``OMP_WAIT_POLICY=PASSIVE``
    with ``--omp-passive``), each run in a fresh process, alternated. The
    drivefx side reuses freed memory as a trial does (``train.allocator="keep"``,
    :mod:`drivefx_core.allocator`); SB3's side keeps glibc's behaviour. So do the
    fresh-process rows of (b) (``--sub-repeats``).
(e) threads: PPO update (fp32) with torch's default threads against 1 thread
    and against ``OMP_WAIT_POLICY=PASSIVE``, each in a fresh process (OpenMP
    reads the policy once, when torch loads it), processes alternated.
(f) allocator: the speed options' PPO update of each extractor of (b) with
    glibc's own allocator against ``train.allocator="keep"`` (freed memory
    reused, :mod:`drivefx_core.allocator`), fresh processes alternated.
(g) simulation backends (issue #25): env steps/s of stock racetrack-v1 and of
    the paper env with ``backend="highway"`` and ``backend="native"``, at 64x64
    (2.0 px/m, the committed protocol) and 150x150, with 1 and 2 envs (2 envs:
    SubprocVecEnv, and also both native envs in this process, DummyVecEnv).

Runs unchanged on CUDA (``--device auto`` picks it). Prints a table and writes
JSON (every repetition's seconds) and a Markdown copy of the table; the table
also gives the ratio of each side's fastest repetition, which shows where a
neighbour disturbed the medians. ``--render FILE.json`` reprints an earlier run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import ratio_helpers  # noqa: E402  (benchmarks/ratio_helpers.py, next to this script)
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from drivefx_core import policy_kwargs  # noqa: E402
from drivefx_core.measure import bench  # noqa: E402
from drivefx_core.speed import (  # noqa: E402
    interleaved,
    machine_info,
    policy_speed_kwargs,
    resolve_device,
    resolve_speed,
)

#: Process environments of the fresh-process comparisons: SB3 as it comes, and drivefx's
#: thread setting (OpenMP threads sleep instead of spinning while they wait).
DEFAULT_ENV = {"OMP_WAIT_POLICY": None}
FAST_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}
SPEED_EXTRACTORS = ("sam_msnet", "nature_cnn", "resnet18", "squeezenet1_1", "mobilenet_v3_small")
PAPER_EXTRACTORS = ("sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18")
console = Console(stderr=True)


def log(msg: str) -> None:
    console.print(f"[dim]{time.strftime('%H:%M:%S')} {msg}[/dim]")


def med(xs: list[float]) -> float:
    return float(statistics.median(xs))


def load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# -- (a) harness overhead -----------------------------------------------------------------


def harness_overhead(extractor: str, steps: int, n_steps: int, repeats: int, device: str,
                     env_config: dict[str, Any]) -> dict[str, Any]:
    """run_trial's training time against a bare SB3 learn() doing the same computation."""
    from drivefx_core.config import Config

    try:
        from drivefx_core.trial import make_trial_spec, run_trial, train_env_seed
    except ImportError as exc:  # the harness is not there yet
        return {"skipped": f"drivefx_core.trial not importable: {exc}"}
    from stable_baselines3 import PPO

    from drivefx_core.scenarios import make_vec_env

    cfg = Config.from_dict({
        "env": {"scenario": "paper", "config": env_config},
        "ppo": {"n_steps": n_steps, "device": device},
        "train": {"steps": steps, "n_envs": 1, "progress": False},
        "eval": {"episodes": 1, "freq": 0},
    })
    seed = 0

    def drivefx_run() -> dict[str, float]:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = run_trial(make_trial_spec(extractor, seed, Path(tmp) / "trial", cfg))
            wall = time.perf_counter() - t0
            if res.state != "done":
                raise RuntimeError(f"run_trial failed: {res.error}")
            ev = json.loads((Path(tmp) / "trial" / "evaluation.json").read_text())
        return {"train": float(res.train_seconds), "wall_minus_eval": wall - float(ev["eval_seconds"])}

    def bare_run() -> dict[str, float]:
        t0 = time.perf_counter()
        venv = make_vec_env("paper", 1, seed=train_env_seed(seed), config=env_config)
        model = PPO("CnnPolicy", venv, seed=seed, verbose=0,
                    policy_kwargs=policy_kwargs(extractor, net_arch=cfg.net_arch()), **cfg.ppo_kwargs())
        venv.seed(train_env_seed(seed))
        t1 = time.perf_counter()
        model.learn(total_timesteps=steps)
        t2 = time.perf_counter()
        venv.close()
        return {"train": t2 - t1, "wall_minus_eval": t2 - t0}

    runs: dict[str, list[dict[str, float]]] = {"drivefx": [], "bare": []}
    drivefx_run()  # warm-up (imports, oneDNN primitives, highway-env caches)
    for r in range(repeats):
        for name in (("drivefx", "bare") if r % 2 == 0 else ("bare", "drivefx")):
            log(f"(a) harness {name} rep {r + 1}/{repeats}")
            runs[name].append(drivefx_run() if name == "drivefx" else bare_run())
    out: dict[str, Any] = {"extractor": extractor, "steps": steps, "n_steps": n_steps,
                           "env_config": env_config, "runs": runs}
    for key in ("train", "wall_minus_eval"):
        d = med([x[key] for x in runs["drivefx"]])
        b = med([x[key] for x in runs["bare"]])
        out[f"{key}_seconds"] = {"drivefx": round(d, 3), "bare": round(b, 3)}
        out[f"{key}_overhead"] = round(d / b - 1, 4)
        out[f"{key}_overhead_best"] = round(min(x[key] for x in runs["drivefx"])
                                            / min(x[key] for x in runs["bare"]) - 1, 4)
    return out


def extractor_overhead(obs_shape, samples: int, repeats: int, device: str) -> dict[str, Any]:
    """PPO update with drivefx's nature_cnn against SB3's NatureCNN (same net_arch)."""
    from stable_baselines3.common.torch_layers import NatureCNN

    net_arch = {"pi": [64, 64], "vf": [64, 64]}
    fns = {
        "drivefx": ratio_helpers.ppo_update_fn(obs_shape, policy_kwargs("nature_cnn", net_arch=net_arch),
                                       samples=samples, device=device)[0],
        "bare_sb3": ratio_helpers.ppo_update_fn(obs_shape, {"features_extractor_class": NatureCNN,
                                                    "features_extractor_kwargs": {"features_dim": 256},
                                                    "net_arch": net_arch},
                                        samples=samples, device=device)[0],
    }
    times = interleaved(fns, repeats, device, warmup=1)
    d, b = med(times["drivefx"]), med(times["bare_sb3"])
    return {"samples": samples, "seconds": times, "drivefx_obs_per_s": round(samples / d, 2),
            "bare_obs_per_s": round(samples / b, 2), "overhead": round(d / b - 1, 4),
            "overhead_best": round(min(times["drivefx"]) / min(times["bare_sb3"]) - 1, 4)}


def fresh_process_times(name: str, obs_shape, samples: int, device: str,
                        variants: Mapping[str, Mapping[str, Any]], repeats: int, *, tag: str,
                        first: int = 0) -> dict[str, list[float]]:
    """Median PPO-update seconds per variant and round, each run in a fresh process.

    ``variants`` maps a name to keyword arguments of ``ratio_helpers.update_in_subprocess``
    (settings read at process start: OpenMP's environment, torch threads, the allocator).
    The order reverses every other round, starting with round ``first``, so that no
    variant always runs first on a machine whose speed drifts.
    """
    keys = list(variants)
    times: dict[str, list[float]] = {k: [] for k in keys}
    for r in range(repeats):
        for k in (keys if (first + r) % 2 == 0 else keys[::-1]):
            log(f"{tag} {k} rep {r + 1}/{repeats}")
            res = ratio_helpers.update_in_subprocess(name, obs_shape, samples=samples, repeats=2, device=device,
                                                     **variants[k])
            times[k].append(med(res["seconds"]))
    return times


# -- (b) speed options on vs off ------------------------------------------------------------


def speed_ratios(names, obs_shape, samples: int, repeats: int, device: str, recalibrate: bool,
                 compile_too: bool, sub_repeats: int) -> list[dict[str, Any]]:
    rows = []
    for name in names:
        log(f"(b) calibrating {name}")
        s = resolve_speed(name, obs_shape, "auto", "auto", device, recalibrate=recalibrate,
                          fused_adam="auto")
        fns = {
            "off": ratio_helpers.ppo_update_fn(obs_shape, policy_kwargs(name), samples=samples, device=device)[0],
            "on": ratio_helpers.ppo_update_fn(obs_shape, policy_kwargs(name, **policy_speed_kwargs(s)),
                                      samples=samples, device=device)[0],
        }
        if compile_too:
            fns["on+compile"] = ratio_helpers.ppo_update_fn(
                obs_shape, policy_kwargs(name, **{**policy_speed_kwargs(s), "compile": True}),
                samples=samples, device=device)[0]
        log(f"(b) PPO update {name}: off vs {s['label']}")
        times = interleaved(fns, repeats, device, warmup=1)
        row = {"extractor": name, "settings": s["label"], "source": s["source"],
               "calibration_obs_per_s": (s["calibration"] or {}).get("obs_per_s"),
               "samples": samples, "seconds": times}
        for k, v in times.items():
            row[f"{k}_obs_per_s"] = round(samples / med(v), 2)
        row["ratio"] = round(med(times["off"]) / med(times["on"]), 3)
        row["ratio_best"] = round(min(times["off"]) / min(times["on"]), 3)
        if compile_too:
            row["ratio_compile"] = round(med(times["off"]) / med(times["on+compile"]), 3)
            row["ratio_compile_best"] = round(min(times["off"]) / min(times["on+compile"]), 3)
        if sub_repeats:
            # every speed option, the thread setting included, which OpenMP reads at process start:
            # SB3 defaults and drivefx's options each in fresh processes, alternated
            sub = fresh_process_times(name, obs_shape, samples, device, {
                "defaults": {"env": DEFAULT_ENV, "allocator": "system"},
                "all": {"speed": s, "env": FAST_ENV, "allocator": "keep"},
            }, sub_repeats, tag=f"(b) PPO update {name} fresh process")
            row["fresh_process_seconds"] = sub
            row["defaults_obs_per_s"] = round(samples / med(sub["defaults"]), 2)
            row["all_obs_per_s"] = round(samples / med(sub["all"]), 2)
            row["ratio_all"] = round(med(sub["defaults"]) / med(sub["all"]), 3)
            row["ratio_all_best"] = round(min(sub["defaults"]) / min(sub["all"]), 3)
        rows.append(row)
    return rows


def speed_ratios_per_process(names: list[str], argv: list[str]) -> list[dict[str, Any]]:
    """Section (b) for each extractor in a fresh run of this script, rows merged in order.

    One process per extractor, so that none is timed in the memory state another
    left: glibc's malloc raises its mmap and trim thresholds after large frees,
    and sam_msnet's 46 MB maps made nature_cnn's fp32 baseline ~10% faster when
    it ran next (2.03x against 2.18-2.31x alone, 10:05 runs).
    """
    import subprocess

    rows = []
    keep = _strip_options(argv, {"--sections", "--extractors", "--out"})
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), *keep, "--sections", "b",
                   "--extractors", name, "--in-process", "--out", str(out)]
            log(f"(b) {name}: fresh process")
            done = subprocess.run(cmd, stdout=subprocess.DEVNULL, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"section (b) for {name} failed (exit {done.returncode}): {' '.join(cmd)}")
            rows += json.loads(out.read_text(encoding="utf-8"))["speed"]
    return rows


def _strip_options(argv: list[str], options: set[str]) -> list[str]:
    """``argv`` without the given value options (``--opt value`` and ``--opt=value``)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in options:
            skip = True
        elif arg.split("=", 1)[0] not in options:
            out.append(arg)
    return out


# -- (c) env -------------------------------------------------------------------------------


def env_ratio(n_envs: int, steps: int, repeats: int) -> dict[str, Any]:
    venvs = {"drivefx": bench.make_bench_vec_env("paper", n_envs, 0),
             "stock": bench.make_bench_vec_env("paper", n_envs, 0, stock=True)}
    try:
        fns = {}
        for k, v in venvs.items():
            v.reset()
            fns[k] = bench.env_step_fn(v, steps, seed=1)
        times = interleaved(fns, repeats, "cpu", warmup=1)
    finally:
        for v in venvs.values():
            v.close()
    sps = {k: round(steps * n_envs / med(v), 2) for k, v in times.items()}
    return {"n_envs": n_envs, "steps_per_env": steps, "seconds": times,
            "drivefx_steps_per_s": sps["drivefx"], "stock_steps_per_s": sps["stock"],
            "ratio": round(sps["drivefx"] / sps["stock"], 3),
            "ratio_best": round(min(times["stock"]) / min(times["drivefx"]), 3)}


# -- (d) end to end ----------------------------------------------------------------------------


def end_to_end(names, obs_shape, rollout: int, n_envs_fast: int, device: str,
               passive: bool, runs_per_cell: int = 2) -> dict[str, Any]:
    """Each cell (extractor x defaults/speed) ``runs_per_cell`` times in fresh processes,
    alternating which side goes first; a cell's seconds are the mean of its runs."""
    rows = []
    for i, name in enumerate(names):
        s = resolve_speed(name, obs_shape, "auto", "auto", device, fused_adam="auto")  # cached by (b)
        runs: dict[str, list[dict[str, Any]]] = {"defaults": [], "speed": []}
        for r in range(runs_per_cell):
            order = ("defaults", "speed") if (i + r) % 2 == 0 else ("speed", "defaults")
            for which in order:
                log(f"(d) PPO.learn {name} {which} run {r + 1}/{runs_per_cell}")
                if which == "defaults":
                    out = ratio_helpers.ppo_in_subprocess(name, "paper", n_envs=1, rollout=rollout,
                                                  device=device, env=DEFAULT_ENV)
                else:
                    out = ratio_helpers.ppo_in_subprocess(name, "paper", n_envs=n_envs_fast, rollout=rollout,
                                                  device=device, speed=s, allocator="keep",
                                                  env=FAST_ENV if passive else DEFAULT_ENV)
                runs[which].append(out)
        cells = {}
        for which, outs in runs.items():
            secs = [o["seconds"] for o in outs]
            steps = outs[0]["timed_steps"]
            cells[which] = {**outs[0], "seconds": statistics.mean(secs), "all_seconds": secs,
                            "steps_per_s": round(steps / statistics.mean(secs), 3),
                            "best_steps_per_s": round(steps / min(secs), 3), "runs": outs}
        rows.append({"extractor": name, "settings": s["label"], **cells,
                     "ratio": round(cells["speed"]["steps_per_s"] / cells["defaults"]["steps_per_s"], 3),
                     "ratio_best": round(cells["speed"]["best_steps_per_s"]
                                         / cells["defaults"]["best_steps_per_s"], 3)})
    tot = {k: (sum(r[k]["timed_steps"] for r in rows), sum(r[k]["seconds"] for r in rows))
           for k in ("defaults", "speed")}
    best = {k: (sum(r[k]["timed_steps"] for r in rows), sum(min(r[k]["all_seconds"]) for r in rows))
            for k in ("defaults", "speed")}
    sps = {k: round(n / t, 3) for k, (n, t) in tot.items()}
    sps_best = {k: round(n / t, 3) for k, (n, t) in best.items()}
    return {"rollout": rollout, "n_envs_fast": n_envs_fast, "omp_passive": passive,
            "runs_per_cell": runs_per_cell, "rows": rows, "compare_steps_per_s": sps,
            "ratio": round(sps["speed"] / sps["defaults"], 3),
            "ratio_best": round(sps_best["speed"] / sps_best["defaults"], 3)}


# -- (e) threads -------------------------------------------------------------------------------


def thread_settings(names, obs_shape, samples: int, repeats: int, device: str) -> list[dict[str, Any]]:
    """OpenMP wait policy and torch threads, each variant in a fresh process (read at start-up)."""
    variants = {
        "default": {"env": {}},
        "1 thread": {"env": {}, "threads": 1},
        "OMP_WAIT_POLICY=PASSIVE": {"env": {"OMP_WAIT_POLICY": "PASSIVE"}},
    }
    rows = []
    for name in names:
        times = fresh_process_times(name, obs_shape, samples, device, variants, repeats, tag=f"(e) {name}")
        base = med(times["default"])
        rows.append({"extractor": name, "samples": samples, "seconds": times,
                     **{f"{k} obs/s": round(samples / med(v), 2) for k, v in times.items()},
                     **{f"{k} ratio": round(base / med(v), 3) for k, v in times.items()},
                     **{f"{k} ratio_best": round(min(times["default"]) / min(v), 3) for k, v in times.items()}})
    return rows


# -- (f) allocator ----------------------------------------------------------------------------


def allocator_ratios(names, obs_shape, samples: int, repeats: int, device: str) -> list[dict[str, Any]]:
    """The speed options' PPO update with glibc's allocator against ``train.allocator="keep"``.

    Fresh processes alternated (the allocator setting is process-wide and holds
    until exit); each side runs the same extractor with the same "auto" decision.
    """
    rows = []
    for i, name in enumerate(names):
        s = resolve_speed(name, obs_shape, "auto", "auto", device, fused_adam="auto")  # cached by (b)
        times = fresh_process_times(name, obs_shape, samples, device, {
            "system": {"speed": s, "allocator": "system"},
            "keep": {"speed": s, "allocator": "keep"},
        }, repeats, tag=f"(f) {name} {s['label']} allocator", first=i)
        rows.append({"extractor": name, "settings": s["label"], "samples": samples, "seconds": times,
                     "system_obs_per_s": round(samples / med(times["system"]), 2),
                     "keep_obs_per_s": round(samples / med(times["keep"]), 2),
                     "ratio": round(med(times["system"]) / med(times["keep"]), 3),
                     "ratio_best": round(min(times["system"]) / min(times["keep"]), 3)})
    return rows


# -- (g) simulation backends --------------------------------------------------------------------

#: (label, env config) of the observations section (g) times: the committed protocol's
#: 64x64 frames at 2.0 px/m, and the scenario's default 150x150 at 2.5 px/m.
BACKEND_SHAPES = (("64x64", {"observation": {"observation_shape": [64, 64], "scaling": 2.0}}),
                  ("150x150", {}))


def _in_process_vec_env(n_envs: int, config: dict[str, Any]):
    """``n_envs`` drivefx paper envs stepped in this process (SB3's DummyVecEnv)."""
    import functools

    from stable_baselines3.common.vec_env import DummyVecEnv

    from drivefx_core.scenarios.vec import make_monitored_env

    return DummyVecEnv([functools.partial(make_monitored_env, "paper", i, None, {"config": dict(config)})
                        for i in range(n_envs)])


def backend_ratios(n_envs: int, steps: int, repeats: int) -> list[dict[str, Any]]:
    """Env steps/s of stock racetrack-v1 and drivefx's paper env on each backend, per shape.

    One row per shape; every variant of a row is timed round-robin in this process (the
    SubprocVecEnv workers of 2 envs are processes of their own). With 2 envs,
    ``native_in_process`` steps both envs in this process (DummyVecEnv), as a batched rollout.
    """
    out = []
    for label, shape_config in BACKEND_SHAPES:
        # the stock env's config replaces whole sub-dicts: merge the observation settings first
        stock_obs = {**bench.stock_config("paper")[1]["observation"], **shape_config.get("observation", {})}
        stock_obs["observation_shape"] = tuple(stock_obs["observation_shape"])
        venvs = {
            "stock": bench.make_bench_vec_env("paper", n_envs, 0, stock=True,
                                              config={"observation": stock_obs}),
            "highway": bench.make_bench_vec_env("paper", n_envs, 0,
                                                config={**shape_config, "backend": "highway"}),
            "native": bench.make_bench_vec_env("paper", n_envs, 0,
                                               config={**shape_config, "backend": "native"}),
        }
        if n_envs > 1:
            venvs["native_in_process"] = _in_process_vec_env(n_envs, {**shape_config, "backend": "native"})
        try:
            fns = {}
            for k, v in venvs.items():
                v.reset()
                fns[k] = bench.env_step_fn(v, steps, seed=1)
            times = interleaved(fns, repeats, "cpu", warmup=1)
        finally:
            for v in venvs.values():
                v.close()
        sps = {k: round(steps * n_envs / med(v), 1) for k, v in times.items()}
        out.append({"shape": label, "n_envs": n_envs, "steps_per_env": steps, "seconds": times,
                    "steps_per_s": sps,
                    "native_vs_stock": round(sps["native"] / sps["stock"], 2),
                    "highway_vs_stock": round(sps["highway"] / sps["stock"], 2),
                    "native_vs_highway": round(sps["native"] / sps["highway"], 2)})
        log(f"(g) {label}, {n_envs} env(s): " + ", ".join(f"{k} {v:.0f}/s" for k, v in sps.items()))
    return out


# -- report ------------------------------------------------------------------------------------


def pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def x(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}x"


def met(ok: bool) -> str:
    return "yes" if ok else "NO"


COLUMNS = ("", "what", "baseline", "drivefx", "ratio (medians)", "ratio (best reps)", "target", "met")


class _Rows:
    def __init__(self) -> None:
        self.rows: list[tuple[str, ...]] = []

    def add_row(self, *cells: str) -> None:
        self.rows.append(tuple(cells))


def table(result: dict[str, Any]) -> Table:
    """The rich table of :func:`rows`."""
    t = Table(title="drivefx speed ratios (one run; interleaved repetitions)")
    for col in COLUMNS:
        t.add_column(col, justify="right" if col in ("baseline", "drivefx") or col.startswith("ratio") else "left")
    for r in rows(result):
        t.add_row(*r)
    return t


def markdown(result: dict[str, Any]) -> str:
    """The same rows as a Markdown table."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows(result)]
    return "\n".join(lines)


def rows(result: dict[str, Any]) -> list[tuple[str, ...]]:
    """One row per ratio: baseline and drivefx medians, median ratio, best-repetition ratio."""
    t = _Rows()
    a = result.get("harness")
    if a and "skipped" not in a:
        t.add_row("(a)", f"run_trial vs bare SB3 learn ({a['extractor']}, {a['steps']} steps), train s",
                  f"{a['train_seconds']['bare']:.2f}", f"{a['train_seconds']['drivefx']:.2f}",
                  pct(a["train_overhead"]), pct(a.get("train_overhead_best")), "<= +3%",
                  met(a["train_overhead"] <= 0.03))
        t.add_row("(a)", "  same, wall incl. env + model setup (final eval excluded), s",
                  f"{a['wall_minus_eval_seconds']['bare']:.2f}", f"{a['wall_minus_eval_seconds']['drivefx']:.2f}",
                  pct(a["wall_minus_eval_overhead"]), pct(a.get("wall_minus_eval_overhead_best")), "", "")
    elif a:
        t.add_row("(a)", "run_trial vs bare SB3", "-", "-", "-", "-", "<= +3%", a["skipped"])
    e = result.get("extractor_overhead")
    if e:
        t.add_row("(a)", "PPO update, DrivefxExtractor nature_cnn vs SB3 NatureCNN, obs/s",
                  f"{e['bare_obs_per_s']:.1f}", f"{e['drivefx_obs_per_s']:.1f}", pct(e["overhead"]) + " time",
                  pct(e.get("overhead_best")) + (" time" if "overhead_best" in e else ""), "<= +3%", met(e["overhead"] <= 0.03))
    for r in result.get("speed", []):
        target = r["extractor"] in ("sam_msnet", "nature_cnn", "resnet18", "squeezenet1_1")
        t.add_row("(b)", f"PPO update {r['extractor']}: fp32 vs {r['settings']}, obs/s",
                  f"{r['off_obs_per_s']:.1f}", f"{r['on_obs_per_s']:.1f}", x(r["ratio"]), x(r.get("ratio_best")),
                  ">= 2x" if target else "-", met(r["ratio"] >= 2) if target else "")
        if "ratio_all" in r:
            t.add_row("(b)", "  fresh processes, + OMP_WAIT_POLICY=PASSIVE, obs/s",
                      f"{r['defaults_obs_per_s']:.1f}", f"{r['all_obs_per_s']:.1f}", x(r["ratio_all"]),
                      x(r.get("ratio_all_best")), ">= 2x" if target else "-",
                      met(r["ratio_all"] >= 2) if target else "")
        if "ratio_compile" in r:
            t.add_row("(b)", "  + torch.compile, obs/s", f"{r['off_obs_per_s']:.1f}",
                      f"{r['on+compile_obs_per_s']:.1f}", x(r["ratio_compile"]), x(r.get("ratio_compile_best")), "", "")
    for r in result.get("env", []):
        t.add_row("(c)", f"env steps/s, paper vs stock racetrack-v1, {r['n_envs']} env(s)",
                  f"{r['stock_steps_per_s']:.1f}", f"{r['drivefx_steps_per_s']:.1f}", x(r["ratio"]),
                  x(r.get("ratio_best")), ">= 1.8x", met(r["ratio"] >= 1.8))
    for r in result.get("backends", []):
        sps, times = r["steps_per_s"], r["seconds"]
        best = min(times["stock"]) / min(times["native"])
        t.add_row("(g)", f"env steps/s {r['shape']}, {r['n_envs']} env(s): stock racetrack-v1 vs "
                  f"paper backend=native (highway backend {sps['highway']:.0f})",
                  f"{sps['stock']:.1f}", f"{sps['native']:.1f}", x(r["native_vs_stock"]), x(best),
                  ">= 10x", met(r["native_vs_stock"] >= 10))
        if "native_in_process" in sps:
            t.add_row("(g)", f"  same, {r['n_envs']} native envs in this process (DummyVecEnv) vs "
                      "SubprocVecEnv", f"{sps['native']:.1f}", f"{sps['native_in_process']:.1f}",
                      x(sps["native_in_process"] / sps["native"]), "", "-", "")
    d = result.get("end_to_end")
    if d:
        extra = " + PASSIVE" if d.get("omp_passive") else ""
        for r in d["rows"]:
            t.add_row("(d)", f"PPO.learn {r['extractor']}: 1 env fp32 vs {r['speed']['n_envs']} envs "
                      f"{r['settings']}{extra}, steps/s", f"{r['defaults']['steps_per_s']:.2f}",
                      f"{r['speed']['steps_per_s']:.2f}", x(r["ratio"]),
                      x(r["ratio_best"]) if "ratio_best" in r else "(1 run each)", ">= 3x", met(r["ratio"] >= 3))
        t.add_row("(d)", "paper compare, 4 extractors (sum of steps / sum of seconds), steps/s",
                  f"{d['compare_steps_per_s']['defaults']:.2f}", f"{d['compare_steps_per_s']['speed']:.2f}",
                  x(d["ratio"]), x(d["ratio_best"]) if "ratio_best" in d else "", ">= 2x",
                  met(d["ratio"] >= 2))
    for r in result.get("allocator", []):
        t.add_row("(f)", f"PPO update {r['extractor']} {r['settings']}: glibc's allocator vs keep, obs/s",
                  f"{r['system_obs_per_s']:.1f}", f"{r['keep_obs_per_s']:.1f}", x(r["ratio"]),
                  x(r.get("ratio_best")), "-", "")
    for r in result.get("threads", []):
        for k in ("1 thread", "OMP_WAIT_POLICY=PASSIVE"):
            t.add_row("(e)", f"PPO update {r['extractor']} fp32, torch defaults vs {k}, obs/s",
                      f"{r['default obs/s']:.1f}", f"{r[k + ' obs/s']:.1f}", x(r[k + " ratio"]),
                      x(r.get(k + " ratio_best")), "-", "")
    return t.rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto")
    p.add_argument("--quick", action="store_true", help="fewer repetitions and samples (~4 min on 2 cores)")
    p.add_argument("--repeats", type=int, default=None, help="timed repetitions (default 3; 2 quick)")
    p.add_argument("--use-cache", action="store_true",
                   help="reuse cached 'auto' decisions instead of calibrating again in this run")
    p.add_argument("--compile", action="store_true", help="also time the speed options + torch.compile in (b)")
    p.add_argument("--sections", default="abcdefg", help="which sections to run (default abcdefg)")
    p.add_argument("--extractors", default=",".join(SPEED_EXTRACTORS), help="extractors of section (b)")
    p.add_argument("--in-process", action="store_true",
                   help="time every extractor of (b) in this process (default: one fresh process each)")
    p.add_argument("--harness-repeats", type=int, default=None,
                   help="alternated runs per side in (a) (default 7; 3 quick): its ratio is small against the noise")
    p.add_argument("--env-repeats", type=int, default=None,
                   help="alternated repetitions per side in (c) (default 5; --repeats quick): with 2 envs "
                        "the workers and this process share the 2 cores with other users' load")
    p.add_argument("--omp-passive", action="store_true",
                   help="count OMP_WAIT_POLICY=PASSIVE among the speed options in (b) and (d): it helps "
                        "a lot when other processes compete for the cores and costs ~10%% on an idle machine")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_ratios.json"))
    p.add_argument("--render", metavar="JSON", help="only print the table (and Markdown) of an earlier run")
    args = p.parse_args(argv)
    if args.render:
        result = json.loads(Path(args.render).read_text(encoding="utf-8"))
        Console(width=160).print(table(result))
        print(markdown(result))
        return 0

    dev = resolve_device(args.device)
    device = dev.type if dev.index is None else str(dev)
    repeats = args.repeats or (2 if args.quick else 3)
    samples = 64 if args.quick else 128
    obs_shape = bench.scenario_obs_shape("paper")
    cores = os.cpu_count() or 1
    result: dict[str, Any] = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {**machine_info(dev), "platform": platform.platform(), "python": platform.python_version()},
        "load_average_start": load(),
        "repeats": repeats,
        "obs_shape": list(obs_shape),
    }
    t0 = time.perf_counter()
    if "a" in args.sections:
        log("(a) harness overhead")
        harness_repeats = args.harness_repeats or (3 if args.quick else 7)
        result["harness"] = harness_overhead("nature_cnn", 256 if args.quick else 384, 128, harness_repeats,
                                             device, {"duration": 40})
        result["extractor_overhead"] = extractor_overhead(obs_shape, samples, repeats + 2, device)
    if "b" in args.sections:
        names = args.extractors.split(",")
        if len(names) > 1 and not args.in_process:
            result["speed"] = speed_ratios_per_process(names, argv if argv is not None else sys.argv[1:])
        else:
            result["speed"] = speed_ratios(names, obs_shape, samples, repeats + 2, device,
                                           recalibrate=not args.use_cache, compile_too=args.compile,
                                           sub_repeats=max(2, repeats - 1) if args.omp_passive else 0)
    if "c" in args.sections:
        result["env"] = []
        env_repeats = args.env_repeats or (repeats if args.quick else max(5, repeats))
        for n in sorted({1, cores}):
            log(f"(c) env paper vs stock, {n} env(s)")
            result["env"].append(env_ratio(n, 100 if args.quick else 200, env_repeats))
    if "d" in args.sections:
        result["end_to_end"] = end_to_end(PAPER_EXTRACTORS, obs_shape, 32 if args.quick else 64, cores, device,
                                          args.omp_passive)
    if "f" in args.sections:
        result["allocator"] = allocator_ratios(args.extractors.split(","), obs_shape, samples, max(2, repeats - 1),
                                               device)
    if "g" in args.sections:
        result["backends"] = []
        for n in sorted({1, 2}):
            result["backends"] += backend_ratios(n, 60 if args.quick else 150, max(3, repeats))
    if "e" in args.sections:
        result["threads"] = thread_settings(("nature_cnn", "squeezenet1_1"), obs_shape, samples, repeats, device)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    result["load_average_end"] = load()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    out.with_suffix(".md").write_text(markdown(result) + "\n", encoding="utf-8")
    Console(width=160).print(table(result))
    m = result["machine"]
    print(f"device {m['device']} ({m['device_name']}), torch {m['torch']}, {m['threads']} threads, "
          f"load average {result['load_average_start']} -> {result['load_average_end']}, "
          f"{result['seconds']:.0f} s; JSON: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
