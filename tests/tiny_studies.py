"""One tiny, really trained study shared by the tests that read a finished study's files.

nature_cnn and a narrow sam_msnet, 2 seeds, 128 steps, 64x64 frames, 10 s
episodes, 1 evaluation episode. Built once per test session (``tiny_robust_study`` in
conftest.py) with its full robustness matrix, since training is the expensive part.
"""

from __future__ import annotations

from drivefx_core.config import parse_value
from drivefx_core.robustness import perturbations as P

SETS = [
    "ppo.n_steps=64",
    "ppo.n_epochs=2",
    "eval.episodes=1",
    "eval.freq=0",
    "env.config.duration=10",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=64",
    "train.torch_threads=1",
    "extractor.features_dim=32",
    "extractors.sam_msnet.widths=[4, 8, 8]",
    "extractors.sam_msnet.hidden=[32]",
]
STEPS = 128
EXTRACTORS = ["nature_cnn", "sam_msnet"]
SEEDS = 2
REPS = 200
N_CONDITIONS = 1 + 2 + 3 * len(P.PERTURBATIONS)  # in-distribution, highway, merge, 10 x 3 levels


def set_args(sets) -> list[str]:
    """``--set`` options for the CLI, one pair per ``KEY=VALUE``."""
    return [a for s in sets for a in ("--set", s)]


def invoke_cli(*args: str):
    """Run ``drivefx ARGS`` in this process (click's runner); returns its result."""
    from click.testing import CliRunner

    from drivefx_core.cli.main import cli

    return CliRunner().invoke(cli, list(args))


def overrides() -> dict:
    """``SETS`` as the overrides mapping of ``compare``."""
    return {k: parse_value(v) for k, _, v in (s.partition("=") for s in SETS)}
