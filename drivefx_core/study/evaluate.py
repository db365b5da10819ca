"""``drivefx evaluate``: a saved trial's model on its scenario and evaluation seeds."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from drivefx_core.config import Config
from drivefx_core.errors import (
    ConfigError,
    DrivefxError,
    first_line,
)
from drivefx_core.evaluation import env_options, eval_seeds, evaluate
from drivefx_core.extractor import loading_saved_model
from drivefx_core.numbers import check_positive_int
from drivefx_core.progress import PhaseBar, format_seconds, phase_bar
from drivefx_core.provenance import atomic_write_json
from drivefx_core.study.folders import STUDY_FILE, check_out_dir, export_source, is_export
from drivefx_core.trialfolder import TrialFolder


class _Estimate:
    """Per episode: the progress bar; off a terminal, one line with the cost of a long
    evaluation once its first episode has been timed."""

    def __init__(self, n: int, bar: PhaseBar, say: bool, say_after_s: float = 10.0) -> None:
        self.n, self.bar, self.say, self.say_after_s = n, bar, say, say_after_s
        self.t0, self.done = time.monotonic(), 0

    def __call__(self, _record: object = None) -> None:
        self.done += 1
        self.bar.advance()
        if self.say and self.done == 1 and self.bar._progress is None and self.n > 1:
            each = time.monotonic() - self.t0
            if each * self.n > self.say_after_s:
                print(f"evaluating {self.n:,} episodes: the first took {each:.1f} s, so about "
                      f"{format_seconds(each * self.n)} in all (Ctrl-C stops it).", file=sys.stderr, flush=True)


def evaluate_run(
    run: str | os.PathLike, episodes: int | None = None, out: str | os.PathLike | None = None,
    progress: bool = False,
):
    """Evaluate ``run``'s ``model.zip`` on its scenario and evaluation seeds (``drivefx evaluate``)."""
    from stable_baselines3 import PPO

    run = Path(run).expanduser()
    if not run.is_dir():
        raise ConfigError(f"run {str(run)!r} is not a folder; pass a trial folder (it holds model.zip).")
    if (run / STUDY_FILE).exists():
        raise ConfigError(
            f"{str(run)!r} is a study folder; pass one of its trial folders, e.g. {str(run)}/<extractor>/seed_0."
        )
    folder = TrialFolder(run)
    if folder.read_config() is None:
        raise ConfigError(f"{str(run)!r} has no readable config.json; it is not a drivefx trial folder.")
    model_path = folder.model_path
    study = run.parent.parent
    source = export_source(study) if is_export(study) else None
    if source is not None and not model_path.is_file():  # X15: not "rerun compare", which an export refuses
        rel = f"{run.parent.name}/{run.name}"
        raise ConfigError(
            f"{str(run)!r} is a trial of an export of {source!r} (results only, no model.zip); "
            f"evaluate the source trial instead: drivefx evaluate {source}/{rel}"
        )
    if not model_path.is_file() and not folder.check(model=False).was_done:
        raise ConfigError(
            f"{str(run)!r} has no model.zip (training did not finish); rerun its train/compare "
            "command to resume it."
        )
    meta = folder.open_finished(model=True, export_of=source).meta  # the checks compare runs
    check_positive_int(episodes, "--episodes", none=True)
    cfg = Config.from_dict(meta["config"])
    n = episodes or cfg.eval.episodes
    if out is not None:
        out = Path(out).expanduser()
        if out.is_dir():
            raise ConfigError(f"--out {str(out)!r} is a folder; pass a .json file path.")
        check_out_dir(out.parent if str(out.parent) else ".", what="folder of --out")
    try:
        with loading_saved_model():
            model = PPO.load(model_path, device="cpu")
    except DrivefxError:
        raise
    except Exception as exc:  # a zip that passes its CRCs but does not load
        first = first_line(exc)
        raise ConfigError(
            f"{str(model_path)!r} cannot be loaded ({type(exc).__name__}: {first[:200]}); rerun the "
            "train/compare command that made it to retrain it from its newest checkpoint."
        ) from None
    with phase_bar(f"evaluating {Path(run).name or run}", total=n, enabled=progress) as bar:
        ev = evaluate(
            model, cfg.env.scenario, seeds=eval_seeds(n, cfg.eval.first_seed),
            env_options=env_options(cfg.env.stack_size, cfg.env.config),
            deterministic=cfg.eval.deterministic, on_episode=_Estimate(n, bar, progress),
        )
    if out is not None:
        atomic_write_json(out, {**ev.to_dict(), "run": str(run), "extractor": meta.get("extractor"),
                                "seed": meta.get("seed")})
    return ev
