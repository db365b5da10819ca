"""Resume for real: checkpoint pruning, the weights a resumed trial continues from, a corrupt checkpoint.

One small trial (nature_cnn, 64x64 frames, 160 steps, a checkpoint every 32) is
trained, then its folder is put in the state a kill after the 128-step checkpoint
leaves (no final model, no evaluation, status still "running"), with two more
faults: the 128 checkpoint is gone and the 96 one is corrupt. The rerun must
resume from 64, from the 64 checkpoint's *weights*: that checkpoint's policy
``log_std`` is marked with a value a fresh PPO never starts from (0), and the
few updates after it move it by well under 0.05.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from drivefx_core.study import train
from drivefx_core.trial import checkpoints
from tests.test_study import _overrides

pytestmark = pytest.mark.slow

STEPS = 160
OVERRIDES = {**_overrides(), "ppo.n_steps": 32, "train.checkpoint_freq": 32, "train.keep_checkpoints": 3,
             "eval.freq": 0}
MARK = -1.5  # log_std written into the 64-step checkpoint; PPO starts from log_std_init = 0


def _load(path: Path):
    from stable_baselines3 import PPO

    from drivefx_core import loading_saved_model

    with loading_saved_model():
        return PPO.load(path, device="cpu")


def _train(out: Path):
    result = train("nature_cnn", steps=STEPS, seed=0, scenario="paper", out=out, overrides=OVERRIDES)
    assert result.state == "done", result.error
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "trial"
    _train(out)
    return out


def test_only_the_newest_checkpoints_are_kept(trained):
    # rollouts of 32 steps; checkpoints at the start of the rollouts after 32, 64, 96, 128
    assert [n for n, _ in checkpoints(trained)] == [128, 96, 64]  # keep_checkpoints = 3: 32 pruned
    files = sorted(p.name for p in (trained / "checkpoints").iterdir())
    assert files == [f"step_{n:09d}.{ext}" for n in (64, 96, 128) for ext in ("json", "zip")]
    for n, path in checkpoints(trained):
        assert _load(path).num_timesteps == n
        assert json.loads(path.with_suffix(".json").read_text())["timesteps"] == n


def test_resume_continues_from_the_newest_readable_checkpoints_weights(trained, tmp_path):
    import shutil

    out = tmp_path / "killed"
    shutil.copytree(trained, out)
    # what a kill after the 128-step checkpoint leaves, minus that checkpoint, and the 96 one corrupt
    for name in ("model.zip", "evaluation.json"):
        (out / name).unlink()
    status = json.loads((out / "status.json").read_text())
    status.update(state="running", phase="training", trained=False, timesteps=128)
    (out / "status.json").write_text(json.dumps(status))
    ckpt = {n: p for n, p in checkpoints(out)}
    ckpt[128].unlink()
    ckpt[128].with_suffix(".json").unlink()
    ckpt[96].write_bytes(b"PK\x03\x04 truncated by a full disk")
    marked = _load(ckpt[64])
    assert marked.num_timesteps == 64
    with torch.no_grad():
        marked.policy.log_std.fill_(MARK)
    marked.save(ckpt[64])

    result = _train(out)
    assert result.resumed_from == 64  # 96 unreadable: the one before it
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "done" and status["attempts"] == 2
    assert status["resumed_from"] == 64 and status["timesteps"] == STEPS
    final = _load(out / "model.zip")
    assert final.num_timesteps == STEPS
    # the 64 checkpoint's weights, trained on: a fresh policy would sit near log_std 0
    assert torch.allclose(final.policy.log_std, torch.full_like(final.policy.log_std, MARK), atol=0.05)
    # the corrupt 96 checkpoint was written again by the resumed run; pruning still holds
    assert [n for n, _ in checkpoints(out)] == [128, 96, 64]
    assert _load(out / "checkpoints" / f"step_{96:09d}.zip").num_timesteps == 96
    with open(out / "progress.csv") as fh:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(fh)]
    assert steps == list(range(32, STEPS + 1, 32))  # logs up to 64 kept, the rest trained again
