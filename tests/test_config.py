"""Config model: defaults, files, --set parsing, validation, rollout resolution (no training)."""

from __future__ import annotations

import dataclasses
import inspect
import textwrap
from pathlib import Path

import pytest

from drivefx_core.config import (
    Config,
    PPOConfig,
    fingerprint_settings,
    load_config,
    parse_sets,
    parse_value,
    resolve_rollout,
)
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.provenance import fingerprint

REPO = Path(__file__).resolve().parents[1]


def test_ppo_defaults_are_sb3_defaults():
    from stable_baselines3 import PPO

    sig = inspect.signature(PPO.__init__).parameters
    for f in dataclasses.fields(PPOConfig):
        assert f.name in sig, f.name
        assert getattr(PPOConfig(), f.name) == sig[f.name].default, f.name
    # and every one of them reaches PPO
    assert set(Config().ppo_kwargs()) == {f.name for f in dataclasses.fields(PPOConfig)}


@pytest.mark.parametrize(
    "text, value",
    [
        ("1e-4", 1e-4),
        ("256", 256),
        ("2_048", 2048),
        ("0.99", 0.99),
        ("true", True),
        ("false", False),
        ("[64, 64]", [64, 64]),
        ("cpu", "cpu"),
        ('"cuda:0"', "cuda:0"),
        ("null", None),
        ("{duration: 20}", {"duration": 20}),
        ("{ duration = 20 }", {"duration": 20}),
    ],
)
def test_parse_value_reads_toml_then_yaml_literals(text, value):
    assert parse_value(text) == value


def test_parse_sets_builds_nested_dicts():
    got = parse_sets([
        "ppo.learning_rate=1e-4",
        "ppo.n_steps=256",
        "env.config.duration=20",
        "env.config.observation.scaling=3.0",
        "extractors.timm/resnet10t.drop_rate=0.1",
        "extractors.sam_msnet.widths=[4, 8, 8]",
    ])
    assert got == {
        "ppo": {"learning_rate": 1e-4, "n_steps": 256},
        "env": {"config": {"duration": 20, "observation": {"scaling": 3.0}}},
        "extractors": {"timm/resnet10t": {"drop_rate": 0.1}, "sam_msnet": {"widths": [4, 8, 8]}},
    }


def test_set_overrides_reach_the_config():
    c = load_config(sets=[
        "ppo.learning_rate=1e-4", "ppo.n_steps=256", "extractor.features_dim=128",
        "env.stack_size=4", "eval.episodes=5", "train.n_envs=2", "extractor.widths=[4, 8]",
    ])
    assert c.ppo.learning_rate == 1e-4 and c.ppo.n_steps == 256
    assert c.extractor.features_dim == 128 and c.env.stack_size == 4
    assert c.eval.episodes == 5 and c.train.n_envs == 2
    assert c.extractor.options == {"widths": [4, 8]}  # a backbone option, checked per extractor
    assert c.ppo_kwargs()["learning_rate"] == 1e-4
    assert c.extractor_kwargs("sam_msnet") == {"features_dim": 128, "widths": [4, 8]}


def test_precedence_file_then_set_then_flags(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[ppo]\nn_steps = 512\nlearning_rate = 1e-3\n[train]\nsteps = 999\n")
    c = load_config(f, sets=["ppo.n_steps=128"], flags={"train.steps": 64, "env.scenario": None})
    assert (c.ppo.n_steps, c.ppo.learning_rate, c.train.steps, c.env.scenario) == (128, 1e-3, 64, "paper")


def test_yaml_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(textwrap.dedent("""
        ppo:
          gamma: 0.95
        extractors:
          sam_msnet: {widths: [4, 8, 8]}
        env:
          config: {duration: 20}
    """))
    c = load_config(f)
    assert c.ppo.gamma == 0.95 and c.env.config == {"duration": 20}
    assert c.extractor_kwargs("sam_msnet")["widths"] == [4, 8, 8]


def test_python_overrides_accept_dotted_and_nested_keys():
    c = load_config(overrides={"ppo.n_steps": 64, "eval": {"episodes": 3}})
    assert c.ppo.n_steps == 64 and c.eval.episodes == 3


def test_round_trip():
    c = load_config(sets=["ppo.clip_range_vf=0.3", "extractors.sam_msnet.widths=[4,8,8]"])
    assert Config.from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    "item, needles",
    [
        ("ppo.learnin_rate=1e-4", ["ppo.learnin_rate", "Did you mean: learning_rate"]),
        ("ppo.seed=3", ["ppo.seed cannot be set", "--seed"]),
        ("ppo.policy_kwargs={}", ["cannot be set"]),
        ("pop.n_steps=3", ["unknown section 'pop'", "Did you mean: ppo"]),
        ("train.setps=3", ["unknown key train.setps", "Did you mean: steps"]),
        ("ppo.n_steps=abc", ["ppo.n_steps must be an integer", "'abc'"]),
        ("ppo.n_steps=1.5", ["ppo.n_steps must be an integer"]),
        ("ppo.n_steps=0", ["ppo.n_steps must be >= 1"]),
        ("ppo.batch_size=1", ["ppo.batch_size must be >= 2"]),
        ("ppo.n_epochs=0", ["ppo.n_epochs must be >= 1"]),
        ("ppo.learning_rate=-1", ["ppo.learning_rate must be > 0"]),
        ("ppo.learning_rate=0", ["ppo.learning_rate must be > 0"]),
        ("ppo.gamma=1.5", ["ppo.gamma must be in (0, 1]"]),
        ("ppo.gamma=0", ["ppo.gamma must be in (0, 1]"]),
        ("ppo.gae_lambda=2", ["ppo.gae_lambda"]),
        ("ppo.normalize_advantage=yes please", ["must be true or false"]),
        ("ppo.device=gpu9", ["ppo.device"]),
        ("train.steps=0", ["train.steps (--steps) must be a positive integer"]),
        ("train.n_envs=0", ["train.n_envs"]),
        ("eval.episodes=0", ["eval.episodes must be >= 1"]),
        ("eval.first_seed=5", ["eval.first_seed must be >= 1000000"]),
        ("study.seeds=0", ["study.seeds (--seeds) must be a positive integer"]),
        ("policy.pi=[64, 0]", ["policy.pi"]),
        ("ppo.n_steps", ["has no '='"]),
        ("ppo..n_steps=3", ["not a dotted key"]),
        ("extractors.sam_msnet=3", ["extractors.<name>.<option>"]),
    ],
)
def test_bad_sets_are_one_line_config_errors(item, needles):
    with pytest.raises(ConfigError) as exc:
        load_config(sets=[item])
    msg = str(exc.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, (n, msg)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo\nn_steps = 3\n")
    with pytest.raises(ConfigError, match="not valid toml"):
        load_config(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="table of sections"):
        load_config(lst)
    typo = tmp_path / "typo.toml"
    typo.write_text("[ppo]\nbatchsize = 32\n")
    with pytest.raises(ConfigError, match=r"config file .*typo\.toml.*Did you mean: batch_size"):
        load_config(typo)


def test_config_errors_are_drivefx_errors():
    assert issubclass(ConfigError, DrivefxError)


def test_resolve_rollout_shrinks_n_steps_and_batch_size():
    c, notes = resolve_rollout(load_config(flags={"train.steps": 100}))
    assert c.ppo.n_steps == 100 and c.ppo.batch_size == 64
    assert any("n_steps reduced from 2048 to 100" in n for n in notes)
    c, notes = resolve_rollout(load_config(flags={"train.steps": 40}))
    assert (c.ppo.n_steps, c.ppo.batch_size) == (40, 40)
    assert any("batch_size reduced from 64 to 40" in n for n in notes)
    c, notes = resolve_rollout(load_config(sets=["train.n_envs=2"], flags={"train.steps": 300}))
    assert c.ppo.n_steps == 150 and c.ppo.n_steps * 2 >= 300
    c, notes = resolve_rollout(load_config(sets=["ppo.n_steps=64"], flags={"train.steps": 100}))
    assert c.ppo.n_steps == 64 and any("becomes 128 steps" in n for n in notes)
    c, notes = resolve_rollout(load_config(flags={"train.steps": 4096}))
    assert c.ppo.n_steps == 2048 and notes == []


def test_fingerprint_ignores_cosmetic_keys_only():
    base = fingerprint(fingerprint_settings(load_config()))
    cosmetic = load_config(sets=["train.progress=false", "train.checkpoint_freq=5", "train.torch_threads=1",
                                 "train.allocator=system"])
    assert fingerprint(fingerprint_settings(cosmetic)) == base
    assert fingerprint(fingerprint_settings(load_config(sets=["ppo.gamma=0.9"]))) != base
    assert fingerprint(fingerprint_settings(load_config(sets=["eval.episodes=3"]))) != base


@pytest.mark.parametrize("name", ["paper.toml", "smoke.toml"])
def test_shipped_configs_load(name):
    c = load_config(REPO / "configs" / name)
    if name == "paper.toml":
        assert c.train.steps == 5_000_000 and c.eval.episodes == 10
        assert c.study.extractors == ["sam_msnet", "mobilenet_v3_small", "squeezenet1_1", "resnet18"]
        assert c.ppo == PPOConfig()  # the paper does not give hyperparameters: SB3 defaults
    else:
        assert c.train.steps <= 5000
