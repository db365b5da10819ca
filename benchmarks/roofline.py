"""Roofline of the PPO update per backbone: achieved FLOP/s and bytes/s per layer against what this CPU sustains.

For each extractor, in a fresh process (so one backbone's allocations do not
shape the next one's), SB3's real ``PPO.train()`` runs one epoch over
``--samples`` stored 150x150 observations (minibatches of 64, as SB3's defaults)
under ``torch.profiler`` with input shapes, twice: with SB3's defaults (fp32,
NCHW, SB3's Adam) and with drivefx's speed options (each ``auto`` decided as a
study would, from the cache when there is one). Each op is then one of:

* **conv / linear** (``aten::convolution``, ``aten::convolution_backward``,
  ``aten::addmm``, ``aten::mm``): FLOPs from its shapes (a multiply-add is 2;
  a backward computes the weight gradient and, except for the first layer,
  whose input is the observation, the input gradient), time from the
  profiler (the op with its children), so achieved GFLOP/s per layer;
* **other** (batch norm, activations, pooling, casts and layout copies, the
  loss, gradient clipping, Adam, sam_msnet's attention kernels): bytes
  estimated as its tensor inputs read once and an output of the largest
  input's size written once, time = self time, so achieved GB/s per op kind.

What the CPU sustains is measured in the same process with the same threads:
square ``torch.mm`` of 1024, 2048 and 4096 in fp32 and in bf16 (the best, GFLOP/s), ``copy_`` of 64 MB
into an existing tensor (GB/s, read + write) and the same into freshly
allocated memory (what glibc's default allocator gives a new activation map).

    python benchmarks/roofline.py --out benchmarks/results/roofline

Writes ``OUT.json`` (every layer row) and ``OUT.md`` (the per-backbone table and
each backbone's slowest layers). The profiler adds a few microseconds per op;
its totals are within a few % of the unprofiled update (both are in the JSON).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

EXTRACTORS = ["sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18", "nature_cnn"]
CONV_FWD, CONV_BWD, LINEAR = "aten::convolution", "aten::convolution_backward", ("aten::addmm", "aten::mm")
GEMM_SIZES = (1024, 2048, 4096)
BYTES = {"float": 4, "c10::BFloat16": 2, "c10::Half": 2, "double": 8, "unsigned char": 1, "long int": 8,
         "int": 4, "bool": 1, "float32": 4, "bfloat16": 2}


# -- what the CPU sustains --------------------------------------------------------------


def _best_seconds(fn, repeats: int = 5) -> float:
    fn()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def sustained() -> dict[str, float]:
    """GEMM GFLOP/s (fp32, bf16) and copy GB/s (into existing memory, into fresh memory)."""
    import torch

    out: dict[str, float] = {}
    for name, dtype in (("gemm_fp32_gflops", torch.float32), ("gemm_bf16_gflops", torch.bfloat16)):
        best = 0.0
        for n in GEMM_SIZES:  # the best of several sizes: AMX's bf16 needs large ones to reach its peak
            a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
            best = max(best, 2 * n**3 / _best_seconds(lambda a=a, b=b: torch.mm(a, b), 3) / 1e9)
        out[name] = round(best, 1)
    x = torch.randn(16_000_000)
    y = torch.empty_like(x)
    out["copy_gbs"] = round(2 * x.numel() * 4 / _best_seconds(lambda: y.copy_(x)) / 1e9, 2)
    out["copy_fresh_gbs"] = round(2 * x.numel() * 4 / _best_seconds(lambda: x.clone()) / 1e9, 2)
    return out


# -- FLOPs and bytes from profiler shapes --------------------------------------------------


def _numel(shape: list[int]) -> int:
    return math.prod(shape) if shape else 0


def conv_flops(grad_out: list[int], inp: list[int], weight: list[int]) -> int:
    """Forward FLOPs of a conv with these shapes (output from the backward's grad_out)."""
    n, cout, ho, wo = grad_out
    _, cin_per_group, kh, kw = weight
    return 2 * n * cout * ho * wo * cin_per_group * kh * kw


def _bytes(shapes: list[list[int]], dtypes: list[str]) -> int:
    sizes = [_numel(s) * BYTES.get(d, 4) for s, d in zip(shapes, dtypes, strict=False) if s]
    return sum(sizes) + (max(sizes) if sizes else 0)


def classify(events: list[Any], obs_shape: tuple[int, ...]) -> dict[str, Any]:
    """Per-layer conv rows, linear totals and per-op 'other' rows from the profiler's raw events.

    A conv/linear op's time is its total (children such as oneDNN's reorders and
    the bias add included); every op outside one of them counts its self time as
    'other'.
    """
    heads = (CONV_FWD, CONV_BWD, *LINEAR)
    convs: dict[tuple, dict[str, Any]] = defaultdict(lambda: {"fwd_s": 0.0, "bwd_s": 0.0, "calls": 0})
    fwd_s: dict[tuple, float] = defaultdict(float)
    linear = {"seconds": 0.0, "flops": 0}
    other: dict[str, dict[str, float]] = defaultdict(lambda: {"seconds": 0.0, "bytes": 0, "calls": 0})
    total = 0.0

    def visit(e: Any, under: bool) -> None:
        nonlocal total
        total += e.self_cpu_time_total / 1e6
        if under:
            pass
        elif e.name == CONV_BWD:
            go, x, w = e.input_shapes[:3]
            row = convs[(tuple(x), tuple(w))]
            row.update(grad_out=go, input=x, weight=w)
            row["bwd_s"] += e.cpu_time_total / 1e6
            row["calls"] += 1
        elif e.name == CONV_FWD:
            fwd_s[(tuple(e.input_shapes[0]), tuple(e.input_shapes[1]))] += e.cpu_time_total / 1e6
        elif e.name in LINEAR:
            a, b = [sh for sh in e.input_shapes if len(sh) == 2][-2:]
            linear["seconds"] += e.cpu_time_total / 1e6
            linear["flops"] += 2 * a[0] * a[1] * b[1]
        else:
            o = other[e.name]
            o["seconds"] += e.self_cpu_time_total / 1e6
            o["calls"] += 1
            o["bytes"] += _bytes(e.input_shapes, list(e.input_dtypes or []))
        for c in e.cpu_children:
            visit(c, under or e.name in heads)

    for e in events:
        if e.cpu_parent is None:
            visit(e, False)
    layers = []
    for key, row in convs.items():
        flops = conv_flops(row["grad_out"], row["input"], row["weight"])
        # the first layer's input is the observation: no input gradient to compute
        first = row["input"][1] == obs_shape[0] and tuple(row["input"][2:]) == tuple(obs_shape[1:])
        row["fwd_s"] = fwd_s.get(key, 0.0)
        row["flops_fwd"] = flops * row["calls"]
        row["flops_bwd"] = flops * row["calls"] * (1 if first else 2)
        row["seconds"] = row["fwd_s"] + row["bwd_s"]
        row["gflops_s"] = (row["flops_fwd"] + row["flops_bwd"]) / row["seconds"] / 1e9 if row["seconds"] else 0.0
        row["first_layer"] = first
        layers.append(row)
    layers.sort(key=lambda r: -r["seconds"])
    conv_s = sum(r["seconds"] for r in layers)
    return {"layers": layers, "linear": linear, "other": dict(other), "total_s": total, "conv_s": conv_s,
            "compute_s": conv_s + linear["seconds"],
            "conv_flops": sum(r["flops_fwd"] + r["flops_bwd"] for r in layers)}


# -- one extractor in this process ---------------------------------------------------------


def profile_update(name: str, speed: dict[str, Any] | None, samples: int) -> dict[str, Any]:
    import torch
    from ratio_helpers import ppo_update_fn
    from torch.profiler import ProfilerActivity, profile

    from drivefx_core import policy_kwargs
    from drivefx_core.options import PAPER_OBS_SHAPE
    from drivefx_core.speed import policy_speed_kwargs

    kw = policy_speed_kwargs(speed) if speed else {}
    fn, _ = ppo_update_fn(PAPER_OBS_SHAPE, policy_kwargs(name, **kw), samples=samples, device="cpu")
    plain_s = _best_seconds(fn, 2)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    out = classify(list(prof.events()), PAPER_OBS_SHAPE)
    out.update(unprofiled_s=plain_s, samples=samples, speed=kw or "SB3 defaults", threads=torch.get_num_threads())
    return out


def worker(args: argparse.Namespace) -> int:
    from drivefx_core.allocator import apply_allocator
    from drivefx_core.options import PAPER_OBS_SHAPE
    from drivefx_core.speed import resolve_speed

    result: dict[str, Any] = {"extractor": args.worker, "sustained": sustained()}
    result["defaults"] = profile_update(args.worker, None, args.samples)
    # drivefx's side: its speed options and the trial's allocator (a fresh process per side
    # would separate them further; the allocator only changes later allocations)
    s = resolve_speed(args.worker, PAPER_OBS_SHAPE, "auto", "auto", "cpu", fused_adam="auto")
    result["allocator_keep"] = apply_allocator("keep")
    result["speed_label"] = s["label"]
    result["speed"] = profile_update(args.worker, s, args.samples)
    print(json.dumps(result, default=float))
    return 0


# -- report ------------------------------------------------------------------------------------


def markdown(result: dict[str, Any]) -> str:
    lines = [f"# Roofline of the PPO update (one epoch of {result['samples']} samples, batch 64, 150x150)", "",
             f"`{result['command']}`, {result['started']}, {result['threads']} torch threads, load average "
             f"{result['load_average_start'][0]:.2f} -> {result['load_average_end'][0]:.2f}.", "",
             "Sustained (same process): the best square GEMM of 1024, 2048, 4096, fp32 / bf16 GFLOP/s, copy_ of 64 MB into existing "
             "/ fresh memory GB/s:", ""]
    lines += ["| extractor | GEMM fp32 | GEMM bf16 | copy | copy (fresh memory) |", "|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        s = r["sustained"]
        lines.append(f"| {r['extractor']} | {s['gemm_fp32_gflops']} | {s['gemm_bf16_gflops']} | {s['copy_gbs']} | "
                     f"{s['copy_fresh_gbs']} |")
    lines += ["", "Per backbone: update seconds (unprofiled), share of conv/linear time, their achieved GFLOP/s "
              "and the fraction of the GEMM peak of the dtype used; the rest ('other') with its estimated GB/s "
              "against copy_ into existing memory.", "",
              "| extractor | side | update s | conv+linear share | conv GFLOP/s | of GEMM peak | other s | "
              "other GB/s | of copy_ | largest other ops (s) |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in result["rows"]:
        s = r["sustained"]
        for side in ("defaults", "speed"):
            p = r[side]
            bf16 = side == "speed" and "bf16" in r["speed_label"]
            peak = s["gemm_bf16_gflops"] if bf16 else s["gemm_fp32_gflops"]
            conv_gf = p["conv_flops"] / p["conv_s"] / 1e9 if p["conv_s"] else 0.0
            other_s = sum(o["seconds"] for o in p["other"].values())
            other_gb = sum(o["bytes"] for o in p["other"].values()) / other_s / 1e9 if other_s else 0.0
            top = sorted(p["other"].items(), key=lambda kv: -kv[1]["seconds"])[:3]
            label = "SB3 defaults" if side == "defaults" else r["speed_label"] + " + allocator keep"
            lines.append(
                f"| {r['extractor']} | {label} | {p['unprofiled_s']:.2f} | "
                f"{p['compute_s'] / max(p['total_s'], 1e-9):.0%} | {conv_gf:.1f} | {conv_gf / peak:.0%} | "
                f"{other_s:.2f} | {other_gb:.1f} | {other_gb / s['copy_gbs']:.0%} | "
                + ", ".join(f"{k.removeprefix('aten::')} {v['seconds']:.2f}" for k, v in top) + " |")
    lines += ["", "Slowest conv layers with the speed options (input, weight, forward + backward seconds, "
              "achieved GFLOP/s):", ""]
    lines += ["| extractor | input | weight | fwd s | bwd s | GFLOP/s |", "|---|---|---|---:|---:|---:|"]
    for r in result["rows"]:
        for row in r["speed"]["layers"][:4]:
            lines.append(f"| {r['extractor']} | {'x'.join(map(str, row['input']))} | "
                         f"{'x'.join(map(str, row['weight']))} | {row['fwd_s']:.3f} | {row['bwd_s']:.3f} | "
                         f"{row['gflops_s']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--extractors", default=",".join(EXTRACTORS))
    p.add_argument("--samples", type=int, default=128, help="stored samples per epoch (default 128: 2 minibatches)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's, one per core)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "roofline"))
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.worker:
        return worker(args)
    import torch

    result: dict[str, Any] = {
        "command": " ".join(["python", "benchmarks/roofline.py", *(argv if argv is not None else sys.argv[1:])]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "platform": platform.platform(),
        "threads": args.threads or torch.get_num_threads(), "samples": args.samples,
        "load_average_start": list(os.getloadavg()), "rows": []}
    for name in args.extractors.split(","):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--samples", str(args.samples),
               "--threads", str(args.threads)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.stderr.write(done.stderr[-3000:])
            raise SystemExit(f"roofline: the worker for {name} failed (exit {done.returncode}): {' '.join(cmd)}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        result["rows"].append(row)
        print(f"{name}: defaults {row['defaults']['unprofiled_s']:.2f} s, {row['speed_label']} "
              f"{row['speed']['unprofiled_s']:.2f} s", flush=True)
    result["load_average_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1, default=float) + "\n", encoding="utf-8")
    out.with_suffix(".md").write_text(markdown(result), encoding="utf-8")
    print(markdown(result))
    print(f"Wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
