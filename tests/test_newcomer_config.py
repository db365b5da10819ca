"""Config files as a newcomer writes them (issue #27): repeated --config (CF2), alias bombs (CF_bomb),
misspelt options of extractors outside the run (T24)."""

from __future__ import annotations

import time

import pytest

from drivefx_core.errors import ConfigError

BOMB = """\
env:
  config:
    duration: 10
extractors:
  sam_msnet:
    bomb:
      a: &a ["x","x","x","x","x","x","x","x","x"]
      b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
      c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
      d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
      e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
      f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
      g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
"""


def test_yaml_alias_bomb_is_refused_at_once(tmp_path):
    """CF_bomb: 2 KB of nested anchors (9^7 values) kept compare busy for over 100 s."""
    from drivefx_core.config import load_config

    path = tmp_path / "bomb.yaml"
    path.write_text(BOMB)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="expands to over 100,000 values"):
        load_config(path)
    assert time.perf_counter() - t0 < 2


def test_yaml_alias_bomb_in_a_set_value_and_a_circular_one(tmp_path):
    from drivefx_core.config import load_file, parse_value

    value = "{a: &a [x,x,x,x,x,x,x,x,x,x], b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a], " \
            "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b,*b], d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c,*c], " \
            "e: [*d,*d,*d,*d,*d,*d,*d,*d,*d,*d]}"
    with pytest.raises(ConfigError, match="--set value"):
        parse_value(value)
    loop = tmp_path / "loop.yaml"
    loop.write_text("extractors:\n  nature_cnn: &x\n    self: *x\n")
    with pytest.raises(ConfigError, match="refers to itself"):
        load_file(loop)


def test_shared_small_aliases_are_fine(tmp_path):
    from drivefx_core.config import load_config

    path = tmp_path / "ok.yaml"
    path.write_text("policy:\n  pi: &h [64, 64]\n  vf: *h\n")
    assert load_config(path).policy.vf == [64, 64]


def test_repeated_config_files_merge_in_order(tmp_path):
    """CF2: ``--config a --config b`` kept only b; now b's keys win over a's, tables merge."""
    from drivefx_core.cli.common import config_source
    from drivefx_core.config import load_config

    a, b = tmp_path / "a.toml", tmp_path / "b.yaml"
    a.write_text("[ppo]\nn_steps = 64\nbatch_size = 16\n[train]\nsteps = 500\n")
    b.write_text("ppo:\n  batch_size: 32\n")
    merged = config_source([str(a), str(b)])
    assert merged == {"ppo": {"n_steps": 64, "batch_size": 32}, "train": {"steps": 500}}
    cfg = load_config(None, (), merged)
    assert (cfg.ppo.n_steps, cfg.ppo.batch_size, cfg.train.steps) == (64, 32, 500)
    assert config_source([str(a)]) == str(a) and config_source([]) is None
    b.write_text("ppo:\n  n_stepz: 1\n")
    with pytest.raises(ConfigError, match="b.yaml"):  # the file that brought the error is named
        config_source([str(a), str(b)])
    with pytest.raises(ConfigError, match="--config is empty"):
        config_source([str(a), ""])


def test_train_and_compare_take_config_more_than_once():
    from drivefx_core.cli.study import compare_command, train_command

    for cmd in (compare_command, train_command):
        opt = next(p for p in cmd.params if p.name == "config_file")
        assert opt.multiple, cmd.name


def test_misspelt_option_of_an_extractor_outside_the_run(tmp_path):
    """T24: ``extractors.sam_msnet.bogus=1`` was accepted while sam_msnet was not in the run."""
    from drivefx_core.study import plan_study

    with pytest.raises(ConfigError, match="'sam_msnet' has no option 'bogus'"):
        plan_study(["nature_cnn"], steps=64, seeds=1, out=tmp_path / "s",
                   sets=["extractors.sam_msnet.bogus=1", "env.config.observation.observation_shape=[64, 64]"])
