"""Example frames: one observation per perturbation and level, as a PNG grid.

Each frame is the newest image of the observation after ``steps`` zero-steering
steps from the reset of race ``seed``, under the perturbation (so delay shows an
older frame and the traffic ones show where the traffic went). Used for
docs/images/perturbations.png and the report's Robustness section::

    python -m drivefx_core.robustness.images docs/images/perturbations.png
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

import drivefx_core.robustness.perturbations as P
from drivefx_core.config import EVAL_SEED_FLOOR
from drivefx_core.evaluation import env_options
from drivefx_core.scenarios import get_scenario, make_env
from drivefx_core.scenarios.rendering import EGO_COLOR, OPPONENT_COLOR, grey_level

EXAMPLE_STEPS = 5
#: bump when the figure changes: cached example grids are redrawn
EXAMPLES_VERSION = 2
#: the docs image's race: two opponents in view after 5 steps (1_000_000 has none)
DOCS_SEED = EVAL_SEED_FLOOR + 6


def _frame(env: Any, seed: int, steps: int) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            break
    return np.asarray(obs)[-1].copy()


def example_frames(
    scenario: str = "paper",
    config: Mapping[str, Any] | None = None,
    stack_size: int | None = None,
    seed: int = EVAL_SEED_FLOOR,
    steps: int = EXAMPLE_STEPS,
) -> dict[str, list[np.ndarray]]:
    """perturbation name -> the frames of levels 0..3 (those defined for ``scenario``)."""
    base_cfg = dict(config or {})
    base = make_env(scenario, **env_options(stack_size, base_cfg or None))
    out: dict[str, list[np.ndarray]] = {}
    try:
        for name, p in P.PERTURBATIONS.items():
            if p.scenarios is not None and scenario not in p.scenarios:
                continue
            frames = []
            for level in P.LEVELS:
                if p.kind == "observation":
                    frames.append(_frame(P.wrap(base, [(name, level)]), seed, steps))
                    continue
                cfg = P.env_config([(name, level)], scenario, base_cfg)
                env = make_env(scenario, **env_options(stack_size, cfg or None))
                try:
                    frames.append(_frame(env, seed, steps))
                finally:
                    env.close()
            out[name] = frames
    finally:
        base.close()
    return out


def _short(v: Any) -> str:
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return f"{v:.2f}".rstrip("0").rstrip(".") if isinstance(v, float) else str(v)


def _label(name: str, v: Any) -> str:
    if name == "grey_weights":  # the weights themselves do not fit: the greys they give

        return f"ego {grey_level(EGO_COLOR, v)}, opp. {grey_level(OPPONENT_COLOR, v)}"
    return _short(v)


def pick_seed(scenario: str, config: Mapping[str, Any] | None, stack_size: int | None,
              seeds: list[int], steps: int = EXAMPLE_STEPS) -> int:
    """The seed among ``seeds`` whose example frame shows the most opponent pixels."""
    obs_cfg = {**get_scenario(scenario).config["observation"], **dict((config or {}).get("observation") or {})}
    grey = grey_level(OPPONENT_COLOR, tuple(obs_cfg["weights"]))
    env = make_env(scenario, **env_options(stack_size, dict(config or {}) or None))
    try:
        counts = [int((_frame(env, s, steps) == grey).sum()) for s in seeds]
    finally:
        env.close()
    return seeds[int(np.argmax(counts))]


def examples_figure(frames: Mapping[str, list[np.ndarray]], title: str = ""):
    """A (perturbations x levels) grid of grey frames with the level's parameter above each."""
    from matplotlib.figure import Figure

    from drivefx_core.report.figures import DPI  # sets the Agg backend

    names = list(frames)
    fig = Figure(figsize=(6.4, 1.62 * len(names) + 0.4), dpi=DPI, layout="constrained")
    axes = fig.subplots(len(names), len(P.LEVELS), squeeze=False)
    for i, name in enumerate(names):
        p = P.get_perturbation(name)
        for lv, ax in zip(P.LEVELS, axes[i], strict=True):
            ax.imshow(frames[name][lv], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            label = "level 0 (none)" if lv == 0 else f"level {lv}: {_label(name, p.value(lv))}"
            ax.set_title(label, fontsize=7)
        axes[i][0].set_ylabel(name, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def write_examples(trial: Any, path: str | Path, seed: int | None = None) -> Path:
    """The example grid for a trial's scenario and observation settings, saved as PNG."""
    cfg = trial.config
    if seed is None:  # a race of the evaluation seeds with opponents in view
        seed = pick_seed(cfg.env.scenario, cfg.env.config, cfg.env.stack_size, trial.eval_seeds()[:10])
    frames = example_frames(cfg.env.scenario, cfg.env.config, cfg.env.stack_size, seed)
    return save_examples(frames, path, f"{cfg.env.scenario}: evaluation race {seed}, after {EXAMPLE_STEPS} "
                                       "zero-steering steps, newest frame")


def save_examples(frames: Mapping[str, list[np.ndarray]], path: str | Path, title: str = "") -> Path:
    from drivefx_core.report.figures import save

    path = Path(path)
    save(examples_figure(frames, title), path)
    return path


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "docs/images/perturbations.png")
    frames = example_frames("paper", seed=DOCS_SEED)
    save_examples(frames, out, f"paper: evaluation race {DOCS_SEED}, after {EXAMPLE_STEPS} zero-steering steps, "
                               "150x150 observation")
    print(f"Wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["example_frames", "examples_figure", "save_examples", "write_examples"]
