"""Where a trial of the CPU-scale protocol spends its time: rollout vs PPO update, per arm.

One trial of ``configs/paper-cpu.toml`` as the results study runs it (64x64 frames at
2.0 px/m, 30 s races, 1 env, n_steps 512, 4 epochs of batch 64, one torch thread,
passive OpenMP as ``--jobs 2`` sets it), each arm with the concrete speed options the
study recorded at planning (``study.json`` arms' ``speed_decision``; ``auto`` decided
now when no study is given). Each arm runs in a fresh process: one warm-up iteration,
then ``--iterations`` timed ones (rollout = the env steps and the policy forward that
chooses each action; update = GAE and the 4 epochs of forward, backward and Adam).

    python benchmarks/profile_protocol.py --study /work/studies/paper-cpu2 \\
        --out benchmarks/results/profile_protocol

``--backends stock,highway,native`` times each arm on highway-env's own code, on its
simulation with drivefx's drawing and look-ups, and on the native backend (issue #25);
``--vec-envs 1,subproc2,dummy2,dummy4`` on one env, 2 in SubprocVecEnv and 2 or 4 in
the trial's process (``train.vec_env="dummy"``), a rollout of n_steps in all.

Writes ``OUT.json`` (every timing, the load average before and after) and ``OUT.md``.
The machine may be shared: the rollout/update split is what to read, absolute times
only against a baseline of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ratio_helpers import ppo_in_subprocess  # noqa: E402  (benchmarks/ratio_helpers.py, next to this script)

from drivefx_core.config import load_config  # noqa: E402

ARMS = ["sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18", "nature_cnn"]
PASSIVE = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0", "OMP_NUM_THREADS": "1"}
#: --backends values: env config keys. "stock" is highway-env's own code throughout (its
#: simulation, road drawing and lane look-ups: the env before issues #5 and #25)
BACKENDS = {
    "native": {"backend": "native"},
    "highway": {"backend": "highway"},
    "stock": {"backend": "highway", "fast_render": False, "fast_lanes": False},
}


def recorded_speed(study: Path | None) -> dict[str, dict]:
    """Each arm's concrete speed options from a study's study.json (empty: decide now)."""
    if study is None:
        return {}
    record = json.loads((study / "study.json").read_text(encoding="utf-8"))
    return {a["label"]: a["speed_decision"]["concrete"] for a in record["arms"] if a.get("speed_decision")}


def layout_of(layout: str) -> tuple[str | None, int]:
    """``"1"`` -> (None, 1); ``"subproc2"`` -> ("subproc", 2); ``"dummy4"`` -> ("dummy", 4)."""
    for kind in ("subproc", "dummy"):
        if layout.startswith(kind) and layout[len(kind):].isdigit():
            return kind, int(layout[len(kind):])
    if layout.isdigit():
        return None, int(layout)
    raise SystemExit(f"--vec-envs: {layout!r} is not 1, subprocN or dummyN")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(REPO / "configs" / "paper-cpu.toml"))
    p.add_argument("--study", type=Path, help="take each arm's speed options from this study's study.json")
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--iterations", type=int, default=1, help="timed PPO iterations of n_steps (default 1)")
    p.add_argument("--backends", default="native",
                   help="simulation backends to time each arm on, in order: native, highway "
                        "(stock simulation, drivefx drawing and look-ups), stock (highway-env's "
                        "code throughout); e.g. stock,highway,native: issue #25's before/after "
                        "in one run")
    p.add_argument("--vec-envs", default="1",
                   help="env layouts per arm and backend, comma-separated: 1 (one env), subprocN "
                        "(N envs, SubprocVecEnv), dummyN (N envs in the trial's process, "
                        "train.vec_env='dummy'); e.g. 1,subproc2,dummy2,dummy4. A rollout is "
                        "n_steps in all: n_steps / N per env")
    p.add_argument("--norm", default=None,
                   help="extractor.norm for every arm (e.g. freeze: what the committed study's "
                        "BatchNorm arms ran; the bench does not calibrate BatchNorm statistics)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "profile_protocol"))
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    for backend in args.backends.split(","):
        if backend not in BACKENDS:
            raise SystemExit(f"--backends: {backend!r} is not one of {', '.join(BACKENDS)}")
    speeds = recorded_speed(args.study)
    result = {"command": " ".join(["python", "benchmarks/profile_protocol.py", *(argv or sys.argv[1:])]),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "platform": platform.platform(),
              "load_average_start": list(os.getloadavg()), "config": args.config,
              "ppo": {"n_steps": cfg.ppo.n_steps, "n_epochs": cfg.ppo.n_epochs, "batch_size": cfg.ppo.batch_size},
              "rows": []}
    for arm in args.arms.split(","):
        speed = {"compile": False, **(speeds.get(arm) or {"precision": "auto", "channels_last": "auto",
                                                       "fused_adam": "auto"})}
        for backend in args.backends.split(","):
            for layout in args.vec_envs.split(","):
                kind, n_envs = layout_of(layout)
                extra: dict = {} if kind is None else {"vec_env": kind}
                if args.norm:
                    extra["extractor_kwargs"] = {"norm": args.norm}
                row = ppo_in_subprocess(arm, cfg.env.scenario, env=PASSIVE, threads=1, n_envs=n_envs,
                                        rollout=cfg.ppo.n_steps, iterations=args.iterations,
                                        n_epochs=cfg.ppo.n_epochs, batch_size=cfg.ppo.batch_size,
                                        speed=dict(speed), **extra,
                                        env_config={**cfg.env.config, **BACKENDS[backend]})
                row["speed_requested"] = speed
                row["backend"] = backend
                row["layout"] = layout
                row["rollout_steps_per_s"] = row["timed_steps"] / row["rollout_seconds"]
                result["rows"].append(row)
                print(f"{arm} ({backend}, {layout}): {row['steps_per_s']:.1f} steps/s, rollout "
                      f"{row['rollout_seconds']:.1f} s ({row['rollout_steps_per_s']:.0f} steps/s), "
                      f"update {row['update_seconds']:.1f} s", flush=True)
    result["load_average_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    lines = [f"# One trial of {Path(args.config).name}: rollout vs update",
             "", f"`{result['command']}`, {result['started']}; load average "
             f"{result['load_average_start'][0]:.2f} before, {result['load_average_end'][0]:.2f} after.", "",
             "| arm | backend | envs | speed options | steps/s | rollout s | rollout steps/s | update s "
             "| update share | 80k steps at this speed |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        sp = r["speed_requested"]
        lines.append(f"| {r['extractor']} | {r.get('backend', '-')} | {r.get('layout', '1')} | "
                     f"{sp.get('precision')}, channels_last {sp.get('channels_last')}, "
                     f"fused_adam {sp.get('fused_adam')} | {r['steps_per_s']:.1f} | {r['rollout_seconds']:.2f} | "
                     f"{r['rollout_steps_per_s']:.0f} | "
                     f"{r['update_seconds']:.2f} | {r['update_seconds'] / r['seconds']:.0%} | "
                     f"{80_000 / r['steps_per_s'] / 60:.0f} min |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"Wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
