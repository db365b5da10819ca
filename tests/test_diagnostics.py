"""Learning diagnostics: measured from the trial's own network, and they change nothing it learns.

Real SB3 PPO trains three updates with and without :class:`LearningDiagnostics`:
every parameter and BatchNorm statistic must be equal (a BatchNorm network under
``norm=train``, where a stray train-mode forward would move the running
statistics). The rows must say what a blind network is (gradient ~0) and what a
healthy one is.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from drivefx_core import calibrate_norm, policy_kwargs
from drivefx_core.diagnostics import LAYER_FIELDS, SUMMARY_FIELDS, LearningDiagnostics
from tests.test_castcache import NoisyImageEnv


def train(name: str, callbacks, steps: int = 96, **kwargs) -> PPO:
    torch.manual_seed(0)
    model = PPO("CnnPolicy", NoisyImageEnv(), n_steps=32, batch_size=16, n_epochs=2, seed=0, device="cpu",
                verbose=0, policy_kwargs=policy_kwargs(name, features_dim=32, **kwargs))
    calibrate_norm(model, np.stack([NoisyImageEnv.observation_space.sample() for _ in range(16)]))
    model.learn(total_timesteps=steps, callback=callbacks)
    return model


def state(model: PPO) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize("name,kwargs", [("mobilenet_v3_small", {"norm": "train"}), ("nature_cnn", {})])
def test_diagnostics_change_no_parameter_and_no_batchnorm_statistic(name, kwargs, tmp_path):
    plain = state(train(name, [], **kwargs))
    diag = LearningDiagnostics(tmp_path / "d.csv", tmp_path / "l.csv")
    watched = state(train(name, [diag], **kwargs))
    assert plain.keys() == watched.keys()
    for k in plain:
        assert torch.equal(plain[k], watched[k]), k
    assert len(diag.rows) == 3  # one row per update, the last at the end of training


class TrainModeForward(BaseCallback):
    """The wrong way: a train-mode forward at each rollout's end (moves BatchNorm statistics)."""

    def _on_rollout_end(self) -> None:
        obs = torch.as_tensor(self.model.rollout_buffer.observations[:8, 0]).float() / 255
        self.model.policy.features_extractor.train()
        self.model.policy.features_extractor(obs)

    def _on_step(self) -> bool:
        return True


def test_the_comparison_can_fail():
    plain = state(train("mobilenet_v3_small", [], norm="train"))
    spoiled = state(train("mobilenet_v3_small", [TrainModeForward()], norm="train"))
    assert any(not torch.equal(plain[k], spoiled[k]) for k in plain)


def _rows(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_rows_tell_a_blind_network_from_a_seeing_one(tmp_path):
    files = {k: (tmp_path / k / "d.csv", tmp_path / k / "l.csv") for k in ("blind", "sees")}
    train("mobilenet_v3_small", [LearningDiagnostics(*files["blind"])], norm="freeze")
    train("mobilenet_v3_small", [LearningDiagnostics(*files["sees"])])
    blind, sees = _rows(files["blind"][0]), _rows(files["sees"][0])
    assert list(blind[0]) == list(SUMMARY_FIELDS)
    assert [int(r["update"]) for r in sees] == [1, 2, 3]
    assert [int(r["timesteps"]) for r in sees] == [32, 64, 96]  # the steps each update learnt from
    assert float(blind[0]["grad_ratio_first"]) < 1e-5 < float(sees[0]["grad_ratio_first"])
    assert float(blind[0]["feature_scale"]) < 1e-3 < float(sees[0]["feature_scale"])
    for r in sees:
        assert 0.0 <= float(r["dormant_fraction"]) <= 1.0
        assert float(r["update_ratio_median"]) > 0  # the update moved the weights
        assert float(r["approx_kl"]) >= 0
    layers = _rows(files["sees"][1])
    assert list(layers[0]) == list(LAYER_FIELDS)
    assert {int(r["update"]) for r in layers} == {1, 3}  # every 16 updates from the first, and the last


def test_a_resumed_attempt_keeps_the_rows_up_to_its_checkpoint(tmp_path):
    path = tmp_path / "d.csv"
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(SUMMARY_FIELDS))
        w.writeheader()
        w.writerows([{"timesteps": t, "update": i + 1} for i, t in enumerate([32, 64, 96])])
    model = train("nature_cnn", [], steps=64)
    diag = LearningDiagnostics(path)
    diag.init_callback(model)
    diag.on_training_start({}, {})
    assert [int(r["timesteps"]) for r in _rows(path)] == [32, 64]


def test_a_real_trial_writes_its_diagnostics_and_its_signal(tmp_path):
    from drivefx_core.study import compare
    from drivefx_core.trialfolder import DIAGNOSTICS_FILE, DIAGNOSTICS_LAYERS_FILE, STATUS_FILE
    from tests.tiny_studies import overrides

    compare(["nature_cnn"], steps=128, seeds=1, out=tmp_path / "s", overrides=overrides())
    trial = tmp_path / "s" / "nature_cnn" / "seed_0"
    rows = _rows(trial / DIAGNOSTICS_FILE)
    assert [int(r["update"]) for r in rows] == [1, 2]  # 128 steps of 64-step rollouts
    assert all(float(r["grad_ratio_median"]) > 0 and float(r["feature_spread"]) > 0 for r in rows)
    assert (trial / DIAGNOSTICS_LAYERS_FILE).is_file()
    status = json.loads((trial / STATUS_FILE).read_text())
    assert status["signal"]["passed"] is True and status["signal"]["frames"] == 64
