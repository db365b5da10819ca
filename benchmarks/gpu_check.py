"""The steps of ``benchmarks/gpu_check.sh``: drivefx on one CUDA device, measured, in one go.

Run by the shell script (which installs the carried wheels first); by hand::

    python benchmarks/gpu_check.py --device cuda            # the real check (< 8 minutes)
    python benchmarks/gpu_check.py --device cpu             # dry run: same steps, tiny sizes
    python benchmarks/gpu_check.py --device cpu --limit-scale 6   # ... on a slow, busy machine

Each step is a subprocess under its own time limit, cut to what is left of
the whole check's budget (``--budget``, default 420 s; the wheels' install
before it takes about half a minute): a step that fails or
runs out of time is recorded with the last lines of its output and the next
step runs. The steps, most important first:

1. ``device``: the card (``nvidia-smi -L``, torch's name, capability, memory),
   torch/CUDA/cuDNN and the versions of drivefx's dependencies;
2. ``bench_auto``: ``drivefx bench`` of the paper's four and nature_cnn with
   precision, channels_last and fused Adam on ``auto`` (measured on the card);
3. ``bench_fp32``: the same with SB3's defaults (fp32), for the ratios, and
   env steps/s for 1 and 2 envs;
4. ``compare``: a tiny ``drivefx compare`` (configs/smoke.toml, 256 steps,
   1 seed, 2 arms) with ``ppo.device`` on the card; each trial's
   ``status.json`` must say where it trained;
5. ``pytest``: ``tests/test_cuda_paths.py`` (its CUDA tests run only here);
6. ``bench_8envs``: end-to-end PPO with 8 envs (``auto`` settings, cached);
7. ``ray``: the Ray executor with a GPU share (``--gpus-per-trial 0.5``), or
   a recorded skip where ``import ray`` fails.

Writes ``gpu_check-<card>.json`` and ``.md`` into ``--results`` (default
benchmarks/results for a real run; the work folder for a dry run, whose
numbers are not results), and copies them with the full log into ``$OUT``
when that is set.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
PAPER = ("sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18", "nature_cnn")
SPEED_AUTO = ("--precision", "auto", "--channels-last", "auto", "--fused-adam", "auto")
TAIL_LINES = 30
#: after a killed step's SIGKILL, how long its output pipe may take to close: the killed group
#: releases it at once; only a process in another session (a Ray daemon) holds it longer
PIPE_GRACE_S = 5
#: the paper study of docs/performance.md: 4 backbones from scratch and the 3 with
#: ImageNet weights (sam_msnet has none), 3 seeds, 5M steps each
STUDY_TRIALS, STUDY_STEPS = 4 * 3 + 3 * 3, 5_000_000

DEVICE_PROBE = r"""
import importlib, json, platform, subprocess, sys, torch
out = {"python": sys.version.split()[0], "platform": platform.platform(), "torch": torch.__version__,
       "cuda_runtime": torch.version.cuda, "cuda_available": torch.cuda.is_available(),
       "cpu_count": __import__("os").cpu_count()}
if torch.cuda.is_available():
    p = torch.cuda.get_device_properties(0)
    out.update(device_name=torch.cuda.get_device_name(0), capability=list(torch.cuda.get_device_capability(0)),
               memory_gib=round(p.total_memory / 2**30, 1), multiprocessors=p.multi_processor_count,
               bf16_supported=torch.cuda.is_bf16_supported(), cudnn=torch.backends.cudnn.version(),
               device_count=torch.cuda.device_count())
try:
    out["nvidia_smi"] = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout.strip()
except Exception as exc:
    out["nvidia_smi"] = f"not run: {type(exc).__name__}: {exc}"
versions = {}
for mod in ("drivefx_core", "stable_baselines3", "gymnasium", "highway_env", "pygame", "numpy", "pandas",
            "scipy", "torchvision", "timm", "rliable", "arch", "ray"):
    try:
        m = importlib.import_module(mod)
        versions[mod] = str(getattr(m, "__version__", getattr(m, "ver", "?")))
    except Exception as exc:
        versions[mod] = f"not importable: {type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''}"
out["versions"] = versions
print(json.dumps(out))
"""


# -- running steps -------------------------------------------------------------------------


class Check:
    """The steps run so far, the budget left, the log."""

    def __init__(self, device: str, budget: float, work: Path, log_path: Path,
                 scale: float = 1.0) -> None:
        self.device = device
        self.scale = scale
        self.dry = device == "cpu"
        self.deadline = time.monotonic() + budget
        self.budget = budget
        self.work = work
        self.log = log_path.open("w", encoding="utf-8")
        self.steps: list[dict[str, Any]] = []

    def left(self) -> float:
        return self.deadline - time.monotonic()

    def run(self, name: str, argv: list[str], limit: float, note: str = "",
            shown: str | None = None) -> dict[str, Any]:
        """Run ``argv`` for at most ``limit`` seconds (less if the budget is nearly spent).

        ``shown``: the command as the log and the report show it (default: ``argv``).
        """
        rec: dict[str, Any] = {"name": name, "command": shown or " ".join(argv), "note": note}
        allowed = min(limit * self.scale, self.left() - 5)
        if allowed < 15 * self.scale:
            rec.update(status="not run", reason=f"the check's {self.budget:.0f} s budget was spent")
            self.steps.append(rec)
            self._log(f"== {name}: not run ({rec['reason']})")
            return rec
        self._log(f"== {name} (limit {allowed:.0f} s): {rec['command']}")
        t0 = time.monotonic()
        # a session of its own, killed as a group: SDL (pygame) swallows SIGTERM, so
        # SIGKILL; and the env subprocesses go with their parent
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, errors="replace", start_new_session=True)
        try:
            output, _ = proc.communicate(timeout=allowed)
            timed_out = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            try:
                output, _ = proc.communicate(timeout=PIPE_GRACE_S)
            except subprocess.TimeoutExpired as exc:  # a process of another session holds the pipe
                partial = exc.output or ""
                output = partial.decode(errors="replace") if isinstance(partial, bytes) else partial
                proc.stdout.close()
                proc.wait()
            timed_out = True
        seconds = time.monotonic() - t0
        self.log.write(output)
        lines = output.rstrip().splitlines()
        rec.update(rc=proc.returncode, seconds=round(seconds, 1), limit_s=round(allowed),
                   status="timeout" if timed_out else ("ok" if proc.returncode == 0 else "failed"),
                   tail=lines[-TAIL_LINES:])
        if timed_out:
            rec["reason"] = f"killed after its {allowed:.0f} s limit"
        elif proc.returncode != 0:
            rec["reason"] = f"exit status {proc.returncode}"
        self._log(f"== {name}: {rec['status']} in {seconds:.1f} s")
        self.steps.append(rec)
        rec["_output"] = output
        return rec

    def skip(self, name: str, reason: str) -> dict[str, Any]:
        rec = {"name": name, "status": "skipped", "reason": reason}
        self._log(f"== {name}: skipped ({reason})")
        self.steps.append(rec)
        return rec

    def _log(self, msg: str) -> None:
        print(msg, flush=True)
        self.log.write(msg + "\n")
        self.log.flush()


def drivefx() -> list[str]:
    """The ``drivefx`` console script next to this Python (the installed entry point)."""
    exe = shutil.which("drivefx")
    return [exe] if exe else [sys.executable, "-m", "drivefx_core.cli.main"]


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def register_entry_points(site: Path) -> Path:
    """drivefx's dist-info (console script and plugin entry points) and ``bin/drivefx`` in ``site``.

    The fallback of gpu_check.sh where pip cannot build drivefx there (no
    setuptools >= 68 in the image, say): with ``site`` and the checkout on
    ``PYTHONPATH`` the plugins load through their entry points, as installed.
    """
    import tomllib

    proj = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    info = site / f"drivefx-{proj['version']}.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: drivefx\nVersion: {proj['version']}\n",
                                   encoding="utf-8")
    lines = ["[console_scripts]", *(f"{k} = {v}" for k, v in proj["scripts"].items())]
    for group, entries in proj.get("entry-points", {}).items():
        lines += ["", f"[{group}]", *(f"{k} = {v}" for k, v in entries.items())]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    module, func = proj["scripts"]["drivefx"].split(":")
    script = site / "bin" / "drivefx"
    script.parent.mkdir(exist_ok=True)
    script.write_text(f"#!{sys.executable}\nimport sys\nfrom {module} import {func}\nsys.exit({func}())\n",
                      encoding="utf-8")
    script.chmod(0o755)
    return info


# -- the steps -------------------------------------------------------------------------------


def step_device(chk: Check) -> dict[str, Any]:
    rec = chk.run("device", [sys.executable, "-c", DEVICE_PROBE], 60, "the card, torch, CUDA, versions",
                  shown=f"{sys.executable} -c DEVICE_PROBE (benchmarks/gpu_check.py)")
    lines = rec.get("_output", "").strip().splitlines()
    try:
        rec["result"] = json.loads(lines[-1])
    except (IndexError, ValueError):
        rec["result"] = None
    return rec


def step_bench(chk: Check, name: str, extra: list[str], limit: float, note: str) -> dict[str, Any]:
    out = chk.work / f"{name}.json"
    names = ["nature_cnn"] if chk.dry else list(PAPER)
    tiny = ["--repeats", "1", "--ppo-rollout", "16"] if chk.dry else []
    # --out, not --json: the JSON goes to the file and the progress lines to the log,
    # so a step killed at its limit still shows how far it got
    argv = [*drivefx(), "bench", *names, "--device", chk.device, "--quick", "--out", str(out),
            *tiny, *extra]
    rec = chk.run(name, argv, limit, note)
    if rec.get("status") == "ok":
        rec.pop("tail", None)  # the JSON is the result
    rec["result"] = read_json(out)
    return rec


def _trials(study: Path) -> list[dict[str, Any]]:
    rows = []
    for status_file in sorted(study.glob("*/seed_*/status.json")):
        st = read_json(status_file) or {}
        speed = st.get("speed") or {}
        ev = read_json(status_file.with_name("evaluation.json")) or {}
        rows.append({
            "trial": f"{status_file.parent.parent.name}/{status_file.parent.name}",
            "state": st.get("state"), "error": st.get("error"), "timesteps": st.get("timesteps"),
            "train_seconds": st.get("train_seconds"), "device": speed.get("device"),
            "device_name": speed.get("device_name"), "speed_label": speed.get("label"),
            "implementation": speed.get("implementation"),
            "mean_survival_s": ev.get("mean_survival_s"),
        })
    return rows


def step_compare(chk: Check, limit: float) -> dict[str, Any]:
    study = chk.work / "compare"
    steps = "128" if chk.dry else "256"
    argv = [*drivefx(), "compare", "sam_msnet", "nature_cnn", "--config", "configs/smoke.toml",
            "--set", f"ppo.device={chk.device}", "--steps", steps, "--seeds", "1",
            "--out", str(study), "--no-progress"]
    rec = chk.run("compare", argv, limit, "tiny study on the card: smoke config, 2 arms, 1 seed")
    rec["result"] = {"trials": _trials(study), "report": (study / "report" / "index.html").is_file()}
    return rec


def step_pytest(chk: Check, limit: float) -> dict[str, Any]:
    argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", "tests/test_cuda_paths.py"]
    rec = chk.run("pytest", argv, limit, "tests/test_cuda_paths.py (its CUDA tests run only on a GPU)")
    summary = next((ln for ln in reversed(rec.get("tail", [])) if re.search(r"passed|failed|error", ln)), "")
    rec["result"] = {"summary": summary.strip("= ")}
    return rec


def step_ray(chk: Check, limit: float) -> dict[str, Any]:
    probe = subprocess.run([sys.executable, "-c", "import ray; print(ray.__version__)"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["?"])[-1]
        return chk.skip("ray", f"`import ray` fails here ({last}); Ray's wheel (~70 MB) does not fit "
                               "what a device run carries, so the GPU share is unmeasured")
    study = chk.work / "ray"
    share = "0" if chk.dry else "0.5"  # a CPU machine has no GPU to share
    argv = [*drivefx(), "compare", "nature_cnn", "--config", "configs/smoke.toml",
            "--set", f"ppo.device={chk.device}", "--steps", "128", "--seeds", "2", "--out", str(study),
            "--executor", "ray", "--gpus-per-trial", share, "--no-progress", "--no-report"]
    rec = chk.run("ray", argv, limit, f"Ray executor, 2 trials, --gpus-per-trial {share}")
    rec["result"] = {"ray": probe.stdout.strip(), "gpus_per_trial": float(share), "trials": _trials(study)}
    return rec


# -- the report --------------------------------------------------------------------------------


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "unknown"


def _by_name(bench: dict[str, Any] | None, part: str) -> dict[str, dict[str, Any]]:
    return {r["extractor"]: r for r in (bench or {}).get(part, [])}


def bench_rows(steps: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per extractor: fp32 against auto, from the bench steps' JSON."""
    auto, fp32 = steps.get("bench_auto", {}).get("result"), steps.get("bench_fp32", {}).get("result")
    many = steps.get("bench_8envs", {}).get("result")
    ea, ef = _by_name(auto, "extractors"), _by_name(fp32, "extractors")
    pa, pf, p8 = _by_name(auto, "ppo"), _by_name(fp32, "ppo"), _by_name(many, "ppo")
    rows = []
    for name in list(dict.fromkeys([*ef, *ea])):
        a, f = ea.get(name, {}), ef.get(name, {})

        def ratio(x: float | None, y: float | None) -> float | None:
            return round(x / y, 2) if x and y else None

        row = {
            "extractor": name,
            "auto_label": a.get("speed_label"),
            "latency_ms_fp32": f.get("latency_ms"), "latency_ms_auto": a.get("latency_ms"),
            "train_obs_per_s_fp32": f.get("train_obs_per_s"), "train_obs_per_s_auto": a.get("train_obs_per_s"),
            "peak_mb_auto": (a.get("memory") or {}).get("train_peak_mb"),
            "ppo_steps_per_s_fp32": pf.get(name, {}).get("steps_per_s"),
            "ppo_steps_per_s_auto": pa.get(name, {}).get("steps_per_s"),
            "ppo_8envs_steps_per_s_auto": p8.get(name, {}).get("steps_per_s"),
        }
        row["train_ratio"] = ratio(row["train_obs_per_s_auto"], row["train_obs_per_s_fp32"])
        row["ppo_ratio"] = ratio(row["ppo_steps_per_s_auto"], row["ppo_steps_per_s_fp32"])
        rows.append(row)
    return rows


def study_cost(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The paper study's hours at the measured PPO steps/s of the paper's four (fastest setting)."""
    rates = {}
    for r in rows:
        if r["extractor"] in PAPER[:4]:
            cands = [v for k, v in r.items() if k.startswith("ppo_") and k.endswith("steps_per_s_auto") and v]
            if cands:
                rates[r["extractor"]] = max(cands)
    if len(rates) < 4:
        return None
    # 3 seeds each from scratch, 3 seeds each pretrained for the three torchvision backbones
    seconds = sum(3 * STUDY_STEPS / v for v in rates.values())
    seconds += sum(3 * STUDY_STEPS / v for k, v in rates.items() if k != "sam_msnet")
    return {"trials": STUDY_TRIALS, "steps_per_trial": STUDY_STEPS, "steps_per_s": rates,
            "hours_one_after_another": round(seconds / 3600, 1)}


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown(report: dict[str, Any]) -> str:
    dev = report.get("device") or {}
    name = dev.get("device_name") or report["card"]
    lines = [
        f"# gpu_check on {name}",
        "",
        f"{report['started']}, `{report['command']}`, {report['seconds']:.0f} s of a {report['budget_s']:.0f} s budget."
        + (" **Dry run on the CPU: plumbing only, not results.**" if report["dry_run"] else ""),
        "",
        f"Device: {dev.get('nvidia_smi') or '-'}; torch {dev.get('torch', '-')}, CUDA {dev.get('cuda_runtime', '-')}, "
        f"cuDNN {dev.get('cudnn', '-')}, capability {dev.get('capability', '-')}, "
        f"{dev.get('memory_gib', '-')} GiB, {dev.get('cpu_count', '-')} CPU cores, Python {dev.get('python', '-')}.",
        "",
        "| step | status | seconds | note |",
        "|---|---|---:|---|",
    ]
    for s in report["steps"]:
        lines.append(f"| {s['name']} | {s['status']} | {_fmt(s.get('seconds'), 1)} | "
                     f"{s.get('reason') or s.get('note') or ''} |")
    rows = report.get("bench") or []
    if rows:
        lines += [
            "",
            "`drivefx bench --quick` (150x150, batch-64 training step; PPO: 1 env, SB3 defaults otherwise).",
            "auto = precision, channels_last and fused Adam measured on this device.",
            "",
            "| extractor | auto chose | ms b=1 fp32 | ms b=1 auto | train obs/s fp32 | train obs/s auto | ratio "
            "| PPO steps/s fp32 | PPO steps/s auto | ratio | PPO 8 envs auto | peak MB auto |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            lines.append(
                f"| {r['extractor']} | {r['auto_label'] or '-'} | {_fmt(r['latency_ms_fp32'])} | "
                f"{_fmt(r['latency_ms_auto'])} | {_fmt(r['train_obs_per_s_fp32'], 1)} | "
                f"{_fmt(r['train_obs_per_s_auto'], 1)} | {_fmt(r['train_ratio'])}x | "
                f"{_fmt(r['ppo_steps_per_s_fp32'], 1)} | {_fmt(r['ppo_steps_per_s_auto'], 1)} | "
                f"{_fmt(r['ppo_ratio'])}x | {_fmt(r['ppo_8envs_steps_per_s_auto'], 1)} | {_fmt(r['peak_mb_auto'], 0)} |"
            )
    env = ((report.get("steps_by_name") or {}).get("bench_fp32", {}).get("result") or {}).get("env") or []
    if env:
        lines += ["", "Env steps/s (paper scenario, random steering): "
                  + ", ".join(f"{e['n_envs']} env(s) {e['steps_per_s']:.0f}" for e in env) + "."]
    cost = report.get("study_cost")
    if cost:
        lines += ["", f"Paper study ({cost['trials']} trials x {cost['steps_per_trial']:,} steps) at the fastest "
                  f"measured PPO steps/s above ({', '.join(f'{k} {v:.0f}' for k, v in cost['steps_per_s'].items())}), "
                  f"one trial after another: **{cost['hours_one_after_another']:,} hours**."]
    for key in ("compare", "ray"):
        res = ((report.get("steps_by_name") or {}).get(key) or {}).get("result") or {}
        trials = res.get("trials") or []
        if trials:
            lines += ["", f"`{key}` trials:", "",
                      "| trial | state | device | speed | implementation | steps | train s |",
                      "|---|---|---|---|---|---:|---:|"]
            for t in trials:
                impl = ", ".join(f"{k}={v}" for k, v in (t["implementation"] or {}).items()) or "-"
                lines.append(f"| {t['trial']} | {t['state']}{': ' + t['error'] if t.get('error') else ''} | "
                             f"{t['device'] or '-'} | {t['speed_label'] or '-'} | {impl} | "
                             f"{_fmt(t['timesteps'])} | {_fmt(t['train_seconds'], 1)} |")
            if "report" in res:
                lines += ["", f"Study report (`drivefx report`): {'written' if res['report'] else 'missing'}."]
    pyt = ((report.get("steps_by_name") or {}).get("pytest") or {}).get("result") or {}
    if pyt.get("summary"):
        lines += ["", f"tests/test_cuda_paths.py: {pyt['summary']}."]
    failed = [s for s in report["steps"] if s["status"] in ("failed", "timeout")]
    for s in failed:
        lines += ["", f"### {s['name']}: {s['status']} ({s.get('reason', '')})", "", "```",
                  *s.get("tail", []), "```"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=os.environ.get("GPU_CHECK_DEVICE", "cuda"),
                    help="cuda (the real check) or cpu (dry run, tiny sizes)")
    ap.add_argument("--budget", type=float, default=float(os.environ.get("GPU_CHECK_BUDGET", 420)),
                    help="seconds for all steps together (default 420)")
    ap.add_argument("--work", default=os.environ.get("GPU_CHECK_WORK", "/tmp/drivefx_gpu_check"))
    ap.add_argument("--steps", default=os.environ.get("GPU_CHECK_STEPS"),
                    help="comma-separated steps to run (default all; e.g. compare,ray to redo two)")
    ap.add_argument("--limit-scale", type=float, default=float(os.environ.get("GPU_CHECK_LIMIT_SCALE", 1)),
                    help="multiply every step's time limit and the budget (a slow or busy dry-run machine)")
    ap.add_argument("--results", default=os.environ.get("GPU_CHECK_RESULTS"),
                    help="folder for gpu_check-<card>.json/.md (default benchmarks/results; dry run: --work)")
    ap.add_argument("--register-entry-points", metavar="SITE",
                    help="only write drivefx's entry points into SITE (gpu_check.sh's fallback), then exit")
    args = ap.parse_args(argv)
    if args.register_entry_points:
        print(f"gpu_check: wrote {register_entry_points(Path(args.register_entry_points))}")
        return 0
    dry = args.device == "cpu"
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    # one speed cache for every step: "auto" is measured once per backbone, then reused
    os.environ["DRIVEFX_CACHE_DIR"] = str(work / "cache")
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    os.environ["DRIVEFX_NO_PROGRESS"] = "1"
    os.environ["PYTHONUNBUFFERED"] = "1"
    os.environ.setdefault("COLUMNS", "160")  # rich tables in the log, not cut at 80 columns
    if dry:  # the path CUDA takes: sam_msnet's torch ops (its C++ kernels are CPU-only)
        os.environ.setdefault("DRIVEFX_SAM_KERNEL", "torch")
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    t0 = time.monotonic()
    chk = Check(args.device, args.budget * args.limit_scale, work, work / "gpu_check.log",
                args.limit_scale)

    envs = ["--ppo-envs", "2"] if dry else ["--ppo-envs", "8", "--ppo-rollout", "512"]
    steps = {
        "bench_auto": lambda: step_bench(chk, "bench_auto", [*SPEED_AUTO, "--no-env"], 180,
                                         "speed options auto, measured on the device"),
        "bench_fp32": lambda: step_bench(chk, "bench_fp32", ["--max-envs", "2"], 120,
                                         "SB3 defaults (fp32), env steps/s for 1-2 envs"),
        "compare": lambda: step_compare(chk, 120),
        "pytest": lambda: step_pytest(chk, 120),
        "bench_8envs": lambda: step_bench(chk, "bench_8envs", [*SPEED_AUTO, "--no-env", "--no-memory", *envs],
                                          120, "end-to-end PPO with 8 envs (SubprocVecEnv), auto settings"),
        "ray": lambda: step_ray(chk, 120),
    }
    chosen = [s.strip() for s in args.steps.split(",") if s.strip()] if args.steps else list(steps)
    unknown = sorted(set(chosen) - set(steps) - {"device"})
    if unknown:
        ap.error(f"unknown step(s) {', '.join(unknown)}; the steps are device, {', '.join(steps)}")
    dev = step_device(chk)  # always: the report names the card
    for name in chosen:
        if name != "device":
            steps[name]()

    info = dev.get("result") or {}
    card = "cpu-dry-run" if dry else slug(info.get("device_name") or "unknown-gpu")
    by_name = {s["name"]: s for s in chk.steps}
    for s in chk.steps:
        s.pop("_output", None)
    rows = bench_rows(by_name)
    report = {
        "card": card, "dry_run": dry, "started": started, "command": " ".join([sys.argv[0], *(argv or sys.argv[1:])]),
        "budget_s": args.budget * args.limit_scale, "seconds": round(time.monotonic() - t0, 1), "device": info,
        "bench": rows, "study_cost": study_cost(rows), "steps": chk.steps,
    }
    results = Path(args.results) if args.results else (work if dry else REPO / "benchmarks" / "results")
    results.mkdir(parents=True, exist_ok=True)
    json_path, md_path = results / f"gpu_check-{card}.json", results / f"gpu_check-{card}.md"
    json_path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    md_path.write_text(markdown({**report, "steps_by_name": by_name}), encoding="utf-8")
    chk.log.close()
    out = os.environ.get("OUT")
    if out:
        for p in (json_path, md_path, work / "gpu_check.log"):
            shutil.copy(p, Path(out) / p.name)
    bad = [s["name"] for s in chk.steps if s["status"] in ("failed", "timeout", "not run")]
    print(f"gpu_check: {len(chk.steps) - len(bad)} of {len(chk.steps)} steps ok or skipped"
          + (f"; not ok: {', '.join(bad)}" if bad else "") + f"; wrote {json_path} and {md_path}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
