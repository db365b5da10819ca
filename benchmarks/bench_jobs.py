"""Whole-study throughput on this machine: trials one after another vs two at once.

Runs the same small but real study (2 arms x 2 seeds: nature_cnn and sam_msnet, 64x64
frames, 30 s episodes, ``--steps`` each, baselines included) with each way of running
it, alternating the modes over ``--rounds`` rounds (the machine may be shared: compare
ratios within a round, not absolute times across runs):

* ``sequential``: ``drivefx compare`` (one trial after another, torch's default threads);
* ``sequential-passive``: the same with ``OMP_WAIT_POLICY=PASSIVE GOMP_SPINCOUNT=0`` exported;
* ``jobs2``: ``--jobs 2`` (two processes, 1 torch thread each, passive OpenMP);
* ``ray``: ``--executor ray`` (a local Ray cluster, 1 CPU per trial);
* ``sequential-1thread``: one after another with ``train.torch_threads=1``.

    python benchmarks/bench_jobs.py --steps 1024 --rounds 2 --out benchmarks/results/bench_jobs

Writes ``OUT.json`` (every wall time) and ``OUT.md`` (a table with ratios to sequential).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = """\
[env]
scenario = "paper"
[env.config]
duration = 30
observation = { observation_shape = [64, 64] }
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 4
[train]
checkpoint_freq = 0
[eval]
episodes = 3
freq = 0
[study]
seeds = 2
"""

MODES = {
    "sequential": ([], {}),
    "jobs2": (["--jobs", "2"], {}),
    "ray": (["--executor", "ray"], {}),
    "sequential-passive": ([], {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0"}),
    "sequential-1thread": (["--set", "train.torch_threads=1"], {}),
}


def run_mode(mode: str, steps: int, config: Path, work: Path) -> float:
    extra, env_extra = MODES[mode]
    out = work / mode
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "SDL_VIDEODRIVER": "offscreen", "DRIVEFX_NO_PROGRESS": "1", **env_extra}
    for key in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT"):
        if key not in env_extra:
            env.pop(key, None)
    cmd = [sys.executable, "-m", "drivefx_core.cli.main", "compare", "nature_cnn", "sam_msnet",
           "--config", str(config), "--steps", str(steps), "--out", str(out), "--no-report",
           "--no-progress", *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{mode} failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--out", default="benchmarks/results/bench_jobs")
    args = ap.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    work = Path(tempfile.mkdtemp(prefix="drivefx-bench-jobs-"))
    config = work / "bench_jobs.toml"
    config.write_text(CONFIG, encoding="utf-8")
    walls: dict[str, list[float]] = {m: [] for m in modes}
    rounds = []
    try:
        for r in range(args.rounds):
            order = modes if r % 2 == 0 else modes[::-1]  # alternate: load drifts cancel out
            row = {}
            for m in order:
                row[m] = round(run_mode(m, args.steps, config, work), 2)
                walls[m].append(row[m])
                print(f"round {r + 1} {m}: {row[m]:.1f} s", flush=True)
            rounds.append(row)
            print(json.dumps({"round": r + 1, **row}), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ratios = [{m: round(row["sequential"] / row[m], 3) for m in row} for row in rounds if "sequential" in row]
    modes = [m for m in modes if all(m in row for row in rounds)]
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    record = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "study": "nature_cnn + sam_msnet x 2 seeds, 64x64, 30 s episodes, n_steps 256, 3 eval episodes",
        "steps": args.steps, "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
        "load_average_after": load, "rounds": rounds, "speedup_vs_sequential": ratios,
        "median_speedup": {m: statistics.median(r[m] for r in ratios) for m in modes} if ratios else {},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    lines = [f"Study wall time (s), {args.steps} steps per trial, 4 trials; speed-up = sequential / mode "
             "(same round)", "", "| round | " + " | ".join(modes) + " |", "|---|" + "---|" * len(modes)]
    for i, row in enumerate(rounds):
        cells = [f"{row[m]:.1f} (x{ratios[i][m]:.2f})" if ratios else f"{row[m]:.1f}" for m in modes]
        lines.append(f"| {i + 1} | " + " | ".join(cells) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
