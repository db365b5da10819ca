"""``drivefx bench``: parse the options, print the tables (the engine: :mod:`drivefx_core.measure.bench`)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import click
from rich.console import Console
from rich.table import Table

from drivefx_core.errors import ConfigError
from drivefx_core.measure.bench import TRAIN_BATCH, run_bench
from drivefx_core.numbers import human
from drivefx_core.provenance import atomic_write_text

CHANNELS_LAST = {"false": False, "true": True, "auto": "auto"}


def _mb(mem: dict[str, Any] | None) -> str:
    if not mem:
        return "-"
    if "error" in mem:
        return "error"
    return f"{mem['train_peak_mb']:.0f}"


def _check_out_file(out: str) -> None:
    """``--out FILE``: its folder exists and is writable, and it is not a folder itself."""
    path = Path(out).expanduser()
    if not str(out).strip() or path.is_dir():
        raise ConfigError(f"--out {out!r} is a folder or empty; pass a file path such as bench.json.")
    folder = path.parent
    if not folder.is_dir():
        raise ConfigError(f"--out {out!r}: folder {str(folder)!r} does not exist; create it or pick another path.")
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"--out {out!r}: folder {str(folder)!r} is not writable; pick another path.")


#: the most envs bench starts at once: compare's limit for train.n_envs (config.TRAIN_SEED_STRIDE)
MAX_BENCH_ENVS = 1000


def _check_env_counts(scenario: str, *, max_envs: int | None, ppo_envs: int | None) -> None:
    """``--max-envs``/``--ppo-envs``: each is a pool of worker processes, bounded like compare's.

    ``--max-envs 100000`` would start pools of 1, 2, ... 100000 processes; refused here,
    before anything is measured, by the same limit and memory estimate as ``train.n_envs``.
    """
    from drivefx_core.measure.bench import scenario_obs_shape
    from drivefx_core.memory import ENV_WORKER_BYTES, check_fits, env_bytes

    for flag, n in (("--max-envs", max_envs), ("--ppo-envs", ppo_envs)):
        if n is None or n < 1:
            continue  # absent, or refused by run_bench as not positive
        if n > MAX_BENCH_ENVS:
            raise ConfigError(f"{flag} {n} is too many: each env is a worker process and bench "
                              f"allows at most {MAX_BENCH_ENVS}; pass a smaller {flag} (default: "
                              "the CPU cores).")
        check_fits(f"{flag} {n}", n * (ENV_WORKER_BYTES + env_bytes(scenario_obs_shape(scenario))),
                   f"pass a smaller {flag}")


def print_tables(result: dict[str, Any], console: Console) -> None:
    m = result["machine"]
    console.print(
        f"[bold]drivefx bench[/bold]  device {m['device']} ({m['device_name']}), torch {m['torch']}, "
        f"cpu {m['cpu_capability']} bf16 {'yes' if m['bf16_supported'] else 'no'}, "
        f"{m['threads']} threads; median of {result['repeats']} repeats"
    )
    t = Table(title=f"extractors on {tuple(result['obs_shape'])} observations")
    for col in ("extractor", "speed", "params", "FLOPs/obs", "ms b=1", "train obs/s", "peak MB"):
        t.add_column(col, justify="left" if col in ("extractor", "speed") else "right",
                     no_wrap=col == "extractor")
    for r in result["extractors"]:
        t.add_row(r["extractor"], r["speed_label"], human(r["params"]), human(r["flops"]),
                  f"{r['latency_ms']:.2f}", f"{r['train_obs_per_s']:.1f}", _mb(r.get("memory")))
    if result["extractors"]:
        console.print(t)
    if result["env"]:
        t = Table(title=f"scenario {result['scenario']}: env steps/s (random steering)")
        for col in ("n_envs", "vec env", "steps/s", "per env"):
            t.add_column(col, justify="right")
        for r in result["env"]:
            t.add_row(str(r["n_envs"]), r["vec_env"], f"{r['steps_per_s']:.1f}",
                      f"{r['steps_per_s'] / r['n_envs']:.1f}")
        console.print(t)
    if result["ppo"]:
        t = Table(title=f"end-to-end PPO on {result['scenario']} (batch 64, 10 epochs)")
        for col in ("extractor", "speed", "n_envs", "n_steps", "steps/s", "rollout s", "update s"):
            t.add_column(col, justify="left" if col in ("extractor", "speed") else "right")
        labels = {r["extractor"]: r["speed_label"] for r in result["extractors"]}
        for r in result["ppo"]:
            t.add_row(r["extractor"], labels.get(r["extractor"], "-"), str(r["n_envs"]), str(r["n_steps"]),
                      f"{r['steps_per_s']:.2f}", f"{r['rollout_seconds']:.2f}", f"{r['update_seconds']:.2f}")
        console.print(t)
    console.print(
        "ms b=1: batch-1 no-grad forward (median). train obs/s: forward + backward + Adam at batch "
        f"{TRAIN_BATCH}. peak MB: training-step memory (CPU: peak RSS growth of a fresh process over its "
        "post-import RSS; CUDA: max_memory_allocated). Compare ratios within one run only."
    )


@click.command("bench")
@click.argument("names", nargs=-1)
@click.option("--scenario", default="paper", show_default=True, help="Scenario for env and PPO timings.")
@click.option("--device", default="auto", show_default=True, help="auto | cpu | cuda | cuda:N.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "auto"]), default="fp32", show_default=True,
              help="Extractor precision (auto: measured per backbone).")
@click.option("--channels-last", "channels_last", type=click.Choice(list(CHANNELS_LAST)), default="false",
              show_default=True, help="channels_last memory format (auto: measured).")
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the extractor (slow first calls).")
@click.option("--fused-adam", "fused_adam", type=click.Choice(list(CHANNELS_LAST)), default="false",
              show_default=True, help="torch's fused Adam instead of SB3's (auto: measured).")
@click.option("--threads", type=int, default=None, help="torch intra-op threads (default: torch's).")
@click.option("--repeats", type=int, default=None, help="Timed repetitions (default 5; 2 with --quick).")
@click.option("--quick", is_flag=True, help="Fewer repetitions and shorter env/PPO runs.")
@click.option("--no-env", is_flag=True, help="Skip env steps/s.")
@click.option("--no-ppo", is_flag=True, help="Skip end-to-end PPO.")
@click.option("--no-memory", is_flag=True, help="Skip the peak-memory subprocesses.")
@click.option("--max-envs", type=int, default=None, help="Env timings for 1..N envs (default: CPU cores).")
@click.option("--ppo-envs", type=int, default=1, show_default=True, help="Envs of the PPO run (SubprocVecEnv if > 1).")
@click.option("--ppo-rollout", type=int, default=None, help="Steps per PPO rollout, all envs (default 128; 64 quick).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")
@click.option("--out", default=None, metavar="FILE", help="Also write the JSON to this file (checked before measuring).")
def bench_command(names, scenario, device, precision, channels_last, compile_, fused_adam, threads, repeats, quick,
                  no_env, no_ppo, no_memory, max_envs, ppo_envs, ppo_rollout, as_json, out) -> None:
    """Measure NAMES (extractors or fnmatch patterns; default: the paper's four and nature_cnn).

    Per extractor: parameters, FLOPs, batch-1 latency, training obs/s at batch 64
    (forward, backward, Adam) and peak training memory. Per scenario: env
    steps/s for 1..cores envs and end-to-end PPO steps/s.
    """
    err = Console(stderr=True)
    if out:  # checked before measuring: a bad path must not lose the whole benchmark
        _check_out_file(out)
    _check_env_counts(scenario, max_envs=max_envs if not no_env else None,
                      ppo_envs=ppo_envs if not no_ppo else None)
    result: dict[str, Any] = {}
    try:
        run_bench(
            tuple(names), scenario=scenario, device=device, precision=precision,
            channels_last=CHANNELS_LAST[channels_last], compile=compile_,
            fused_adam=CHANNELS_LAST[fused_adam], threads=threads, repeats=repeats,
            quick=quick, env=not no_env, ppo=not no_ppo, memory=not no_memory, max_envs=max_envs,
            ppo_envs=ppo_envs, ppo_rollout=ppo_rollout,
            log=None if as_json else (lambda msg: err.print(f"[dim]{msg}[/dim]")),
            into=result,
        )
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: what was measured is still worth showing
        if result.get("extractors") or result.get("env") or result.get("ppo"):
            if as_json:
                click.echo(json.dumps(result | {"interrupted": True}, indent=2))
            else:
                print_tables(result, Console())
        raise
    text = json.dumps(result, indent=2)
    if out:
        try:
            atomic_write_text(out, text + "\n")
        except OSError as exc:  # the disk filled up meanwhile: the results still reach stdout
            click.echo(text)
            raise ConfigError(f"cannot write --out {out!r} ({exc.strerror or exc}); the JSON is printed "
                              "above instead.") from None
    if as_json:
        click.echo(text)
    else:
        print_tables(result, Console())
