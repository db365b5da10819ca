"""The progress line through every phase of a trial, and its ETA (issue #27, item 1).

The ETA model is checked on a scripted clock (exact phase times), then a real
``drivefx compare`` with SB3's phase structure runs in a pseudo-terminal: the line
must show the update and the evaluations, and its ETA at half the rollout steps
must be within 20% of the time the trial really took from there (at the first half's
pace: a shared machine's load may change in between).
"""

from __future__ import annotations

import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivefx_core.progress import EtaModel, format_seconds

ROOT = Path(__file__).resolve().parents[1]
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _play(model: EtaModel, clock: FakeClock, *, target=256, rollout=64, step_s=0.01, update_s=2.0,
          episode_s=1.0, freq=128, periodic=2, final=3, untrained=3, probe_at=None):
    """Drive the model through a whole trial as SB3 and the trial call it; returns
    {steps: (estimate, true remaining)} probed at each step in ``probe_at``."""
    probes: dict[int, tuple[float | None, float]] = {}
    log: list[tuple[int, float | None, float]] = []

    def evaluation(kind, n):
        model.eval_start(kind, n)
        for _ in range(n):
            clock.t += episode_s
            model.episode_done()
        model.eval_end()

    evaluation("untrained", untrained)
    model.training_start(0, rollout, freq, periodic, 0)
    steps, last = 0, 0
    while steps < target:
        if freq and steps - last >= freq:
            last = steps
            evaluation("periodic", periodic)
        model.rollout_start(steps)
        for _ in range(rollout):
            clock.t += step_s
            steps += 1
            model.step(steps)
            log.append((steps, model.remaining(), clock.t))
        model.rollout_end(steps)
        clock.t += update_s
    model.training_end(steps)
    evaluation("final", final)
    end = clock.t
    for steps, est, t in log:
        if probe_at and steps in probe_at:
            probes[steps] = (est, end - t)
    return probes, end


def test_eta_counts_updates_and_evaluations_exactly_on_constant_phase_times():
    clock = FakeClock()
    model = EtaModel(256, final_episodes=3, rollout_size=64, clock=clock)
    assert model.remaining() is None  # nothing measured: "measuring", never a made-up 0
    probes, _ = _play(model, clock, probe_at={32, 128, 129, 200, 256})
    assert probes[32][0] is None  # the first update is not measured yet
    for steps in (128, 129, 200, 256):
        est, true = probes[steps]
        assert est == pytest.approx(true, abs=1e-6), (steps, est, true)
    assert model.remaining() == 0 and model.phase == "done"


def test_eta_counts_down_inside_an_update_and_an_evaluation():
    clock = FakeClock()
    model = EtaModel(128, final_episodes=2, rollout_size=64, clock=clock)
    model.eval_start("untrained", 2)
    clock.t += 1.0
    model.episode_done()
    clock.t += 1.0
    model.episode_done()
    model.eval_end()
    model.training_start(0, 64)
    model.rollout_start(0)
    clock.t += 0.64
    model.step(64)
    model.rollout_end(64)
    clock.t += 3.0
    model.rollout_start(64)  # first update measured: 3 s
    clock.t += 0.64
    model.step(128)
    model.rollout_end(128)
    assert model.describe() == "update 2/2"
    left = model.remaining()  # the update (3 s) and the final evaluation (2 x 1 s)
    assert left == pytest.approx(5.0)
    clock.t += 1.0
    assert model.remaining() == pytest.approx(4.0)  # the clock runs on inside the update
    clock.t += 5.0
    assert model.remaining() == pytest.approx(2.0)  # a slow update: never negative, evals left
    model.training_end(128)
    model.eval_start("final", 2)
    assert model.describe() == "final eval 0/2 episodes"
    clock.t += 0.5
    assert model.remaining() == pytest.approx(1.5)


def test_periodic_schedule_matches_periodic_eval():
    """The evaluations ahead are those PeriodicEval will run (at rollout starts, every freq steps)."""
    model = EtaModel(1000, rollout_size=96)
    model.eval_freq = 200
    # rollout starts 0, 96, ..., 960: evaluations where start - last >= 200
    starts, last, want = range(0, 1000, 96), 0, 0
    for r in starts:
        if r - last >= 200:
            want, last = want + 1, r
    assert model._schedule(0, True) == (len(starts), len(starts), want)
    assert format_seconds(None) == "measuring" and format_seconds(65.4) == "0:01:05"


# -- a real compare in a pseudo-terminal --------------------------------------------------

TINY_SB3 = [  # SB3's phase structure (rollout, then n_epochs over it), in well under a minute
    "--set", "ppo.n_steps=128", "--set", "ppo.batch_size=64", "--set", "ppo.n_epochs=10",
    "--set", "env.config.duration=10", "--set", "env.config.observation.observation_shape=[64, 64]",
    "--set", "eval.episodes=3", "--set", "eval.freq=256", "--set", "eval.periodic_episodes=2",
    "--set", "train.checkpoint_freq=0", "--set", "train.torch_threads=1",
]


def _run_in_pty(args: list[str], columns: int = 150, timeout: float = 240.0) -> list[tuple[float, str]]:
    """Run ``drivefx ARGS`` on a pseudo-terminal; (seconds since start, text) per chunk read."""
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("DRIVEFX_NO_PROGRESS", "COLUMNS", "LINES",
                                                             "TTY_COMPATIBLE")}
    env.update(TERM="xterm-256color", SDL_VIDEODRIVER="offscreen")
    exe = Path(sys.executable).with_name("drivefx")
    t0 = time.monotonic()
    proc = subprocess.Popen([str(exe), *args], stdin=slave, stdout=slave, stderr=slave, env=env,
                            cwd=ROOT, close_fds=True)
    os.close(slave)
    chunks: list[tuple[float, str]] = []
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not data:
                    break
                chunks.append((time.monotonic() - t0, data.decode("utf-8", "replace")))
            elif proc.poll() is not None:
                break
            if time.monotonic() - t0 > timeout:
                proc.kill()
                raise AssertionError("compare did not finish in time:\n" + "".join(c for _, c in chunks)[-3000:])
    finally:
        proc.wait()
        os.close(master)
    assert proc.returncode == 0, "".join(c for _, c in chunks)[-3000:]
    return chunks


def _frames(chunks: list[tuple[float, str]]) -> list[tuple[float, str]]:
    """Each redraw of a line, without escape codes, with the time it was read."""
    out = []
    for t, text in chunks:
        for part in re.split(r"[\r\n]", ANSI.sub("", text)):
            if part.strip():
                out.append((t, part.strip()))
    return out


def _pace_change(frames: list[tuple[float, str]], steps: int) -> float:
    """Steps per second in the second half of training over those in the first half (from the
    first step counted), read off the progress line's step counter and the time each frame came."""
    pat = re.compile(rf" (\d+)/{steps} steps")
    seen = [(t, int(m[1])) for t, f in frames if (m := pat.search(f))]
    t1, k1 = next((t, k) for t, k in seen if k > 0)
    t_half = next(t for t, k in seen if k >= steps // 2)
    t_full = next(t for t, k in seen if k >= steps)
    first = (steps // 2 - k1) / (t_half - t1)
    second = (steps - steps // 2) / (t_full - t_half)
    return second / first


def _seconds(hms: str) -> float:
    h, m, s = (int(x) for x in hms.split(":"))
    return 3600 * h + 60 * m + s


def test_compare_in_a_terminal_shows_every_phase_and_a_true_eta(tmp_path):
    out = tmp_path / "study"
    # long enough that the ETA's whole-second display is well inside 20% of what is left
    steps = 4096
    n = steps // 128
    chunks = _run_in_pty(["compare", "nature_cnn", "--steps", str(steps), "--seeds", "1", "--out", str(out),
                          *TINY_SB3])
    frames = _frames(chunks)
    text = "\n".join(f for _, f in frames)
    for phase in ("untrained eval", f"rollout 1/{n}", f"update 1/{n}", f"update {n}/{n}", "periodic eval",
                  "final eval", "scripted baselines", "report"):
        assert phase in text, (phase, text[-3000:])
    # the trial ends when its result line is printed (the run's own line for it)
    end = next(t for t, f in frames if "nature_cnn seed 0: return" in f)
    half = [(t, f) for t, f in frames if f" {steps // 2}/{steps} " in f and "ETA" in f]
    assert half, text[-3000:]
    t_half, frame = half[0]
    m = re.search(r"ETA (\d+:\d\d:\d\d)", frame)
    assert m, frame
    eta, true = _seconds(m.group(1)), end - t_half
    # an ETA predicts at the pace so far; on a shared machine the pace of the second half can
    # differ (other work started or ended), so the truth it is held to is the time left at the
    # first half's pace: the time taken, times how much faster the second half's steps went
    speedup = _pace_change(frames, steps)
    error = abs(eta - true * speedup) / (true * speedup)
    print(f"ETA at {steps // 2}/{steps} steps: {eta:.0f} s; the trial really took {true:.1f} s more, its "
          f"steps {speedup:.2f}x as fast as before (error {error:.0%}); the whole compare "
          f"{chunks[-1][0] - t_half:.1f} s more")
    assert error <= 0.20, (eta, true, speedup, frame)
    # no line claims the trial is over while it runs: the ETA never reads 0 before the final evaluation
    zero = [f for t, f in frames if "ETA 0:00:00" in f and "final eval" not in f and t < end - 3]
    assert not zero, zero[:3]
