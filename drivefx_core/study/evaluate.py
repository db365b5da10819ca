"""``drivefx evaluate``: a saved trial's model on its scenario and evaluation seeds."""

from __future__ import annotations

import os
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
from drivefx_core.provenance import atomic_write_json
from drivefx_core.study.folders import STUDY_FILE, check_out_dir, export_source, is_export
from drivefx_core.trialfolder import TrialFolder


def evaluate_run(
    run: str | os.PathLike, episodes: int | None = None, out: str | os.PathLike | None = None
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
    ev = evaluate(
        model, cfg.env.scenario, seeds=eval_seeds(n, cfg.eval.first_seed),
        env_options=env_options(cfg.env.stack_size, cfg.env.config),
        deterministic=cfg.eval.deterministic,
    )
    if out is not None:
        atomic_write_json(out, {**ev.to_dict(), "run": str(run), "extractor": meta.get("extractor"),
                                "seed": meta.get("seed")})
    return ev
