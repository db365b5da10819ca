"""SG08 benchmark: SIGTERM a real ``compare`` with ``train.n_envs=2``, N times; every stop within 10 s?

Each try starts a tiny compare (nature_cnn, 64x64 frames, rollouts of 32 steps x 2 envs),
waits until status.json says ``phase=training``, waits a random 0-1.5 s more (the signal
must land at every moment of a step: inside ``step_wait`` between two workers' replies is
the one that hung), sends SIGTERM to the run's process only (``kill PID``), and measures
until it exits. A try passes when the run exits within the limit with status 143, says
"Stopped by SIGTERM" and leaves no study.lock and no process behind.

    python benchmarks/sigterm_n_envs2.py --tries 20          # exit 1 unless 20 of 20 pass
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETS = ["ppo.n_steps=32", "ppo.n_epochs=1", "eval.episodes=1", "eval.freq=0", "env.config.duration=5",
        "env.config.observation.observation_shape=[64, 64]", "train.checkpoint_freq=64",
        "train.torch_threads=1", "extractor.features_dim=32", "train.n_envs=2"]


def _session_pids(sid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def one_try(out: Path, limit: float, rng: random.Random) -> dict:
    exe = Path(sys.executable).with_name("drivefx")
    args = [str(exe), "compare", "nature_cnn", "--steps", "100000", "--seeds", "1", "--out", str(out),
            "--no-report", "--no-progress", *[a for s in SETS for a in ("--set", s)]]
    env = {**os.environ, "DRIVEFX_NO_PROGRESS": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    status = out / "nature_cnn" / "seed_0" / "status.json"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        try:
            if json.loads(status.read_text()).get("phase") == "training":
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    time.sleep(rng.uniform(0, 1.5))
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        err = "(no exit within 60 s)"
    took = time.monotonic() - t0
    time.sleep(0.5)
    left = _session_pids(proc.pid)
    for pid in left:  # never leave anything behind
        os.kill(pid, signal.SIGKILL)
    rc = proc.wait()
    ok = (took < limit and rc == 143 and "Stopped by SIGTERM" in err and not (out / "study.lock").exists()
          and not left)
    return {"seconds": round(took, 2), "rc": rc, "ok": ok, "left": len(left),
            "lock_left": (out / "study.lock").exists(), "err_tail": err.strip().splitlines()[-1:]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=20)
    ap.add_argument("--limit", type=float, default=10.0, help="seconds a stop may take")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the tries as JSON here")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    tries = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.tries):
            r = one_try(Path(tmp) / f"try_{i}", a.limit, rng)
            tries.append(r)
            print(f"try {i + 1:>2}: {r['seconds']:6.2f} s  rc {r['rc']}  {'ok' if r['ok'] else 'FAIL'}  "
                  f"{' '.join(r['err_tail'])}", flush=True)
    passed = sum(r["ok"] for r in tries)
    secs = sorted(r["seconds"] for r in tries)
    print(f"{passed} of {len(tries)} stopped within {a.limit:g} s (median {secs[len(secs) // 2]:.2f} s, "
          f"max {secs[-1]:.2f} s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    if a.json:
        Path(a.json).write_text(json.dumps({"tries": tries, "passed": passed}, indent=2) + "\n")
    return 0 if passed == len(tries) else 1


if __name__ == "__main__":
    sys.exit(main())
