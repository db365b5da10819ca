"""A real trial of the committed protocol on both backends gives the same evaluation.json.

configs/paper-cpu.toml with nature_cnn, one PPO iteration (512 steps) and 3 final
races, run by the CLI in two fresh processes side by side, one per backend. The
evaluation files must be byte-identical except the wall-clock timings, the
fingerprint (the backend key is a setting) and model.zip's hash (SB3 stores wall
times in its data); the trained weights and optimizer state must be identical.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: evaluation.json fields that differ between any two runs or settings, not results
NOT_RESULTS = ("train_seconds", "eval_seconds", "fingerprint", "model_sha256")


def _trial(out: Path, backend: str) -> subprocess.Popen:
    args = ["compare", "nature_cnn", "--config", str(REPO / "configs" / "paper-cpu.toml"),
            "--steps", "512", "--seeds", "1", "--out", str(out)]
    for s in (f"env.config.backend={backend}", "eval.episodes=3", "extractor.precision=fp32",
              "extractor.channels_last=false", "extractor.fused_adam=false"):
        args += ["--set", s]
    code = "import sys; from drivefx_core.cli.main import cli; sys.exit(cli(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _member_hash(model: Path, name: str) -> str:
    return hashlib.sha256(zipfile.ZipFile(model).read(name)).hexdigest()


@pytest.mark.slow
def test_a_protocol_trial_is_byte_identical_on_both_backends(tmp_path):
    runs = {b: _trial(tmp_path / b, b) for b in ("highway", "native")}
    for backend, proc in runs.items():
        output, _ = proc.communicate(timeout=900)
        assert proc.returncode == 0, f"{backend} trial failed:\n{output[-3000:]}"
    trials = {b: tmp_path / b / "nature_cnn" / "seed_0" for b in runs}
    untrained = {b: (t / "evaluation_untrained.json").read_bytes() for b, t in trials.items()}
    assert untrained["highway"] == untrained["native"]
    final = {b: json.loads((t / "evaluation.json").read_text()) for b, t in trials.items()}
    assert final["native"]["timesteps"] == 512 and final["native"]["episodes"] == 3
    for name in NOT_RESULTS:
        for record in final.values():
            record.pop(name)
    assert json.dumps(final["highway"], indent=2) == json.dumps(final["native"], indent=2)
    for member in ("policy.pth", "policy.optimizer.pth"):
        assert len({_member_hash(t / "model.zip", member) for t in trials.values()}) == 1
