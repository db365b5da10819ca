"""The report's media, recorded when the work is done: one evaluation episode per arm, replayed.

:func:`record_media` loads each arm's first finished ``model.zip``, replays its first
evaluation race (a GIF) and, for an arm with ``SpatialAttention`` modules, draws the attention
maps over three of its observations; it writes them into ``STUDY/media/`` with ``media.json``
(what each file shows, the warnings). ``drivefx compare`` records them before its report,
and ``drivefx report STUDY --media`` on request. :func:`read_media` is what the report does
with them: it reads ``media.json`` and names the files; it never replays anything itself.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivefx_core.errors import first_line
from drivefx_core.provenance import atomic_write_json, read_json
from drivefx_core.report.data import ArmData, StudyData, TrialData, load_study
from drivefx_core.runtime.machine import threads
from drivefx_core.trialfolder import TrialFolder

MEDIA_DIR = "media"
MEDIA_FILE = "media.json"
MEDIA_FORMAT = 1


def media_command(study: str | Path) -> str:
    """The command that records the media of ``study``."""
    import shlex

    return f"drivefx report {shlex.quote(str(study))} --media"


def _first_model_trial(arm: ArmData) -> TrialData | None:
    for t in arm.done:
        if t.model_path is not None:
            return t
    return None


def _replay(study: StudyData, out: Path, log: Callable[[str], None]) -> tuple[dict[str, Any], list[str], list[Path], dict[str, Any]]:
    """Per arm: one evaluation episode as a GIF and, with SAM, an attention figure, into ``out``."""
    from drivefx_core.report.animation import load_model, play_episode, write_gif
    from drivefx_core.report.attention import attention_figure, pick_frames
    from drivefx_core.report.figures import save

    media: dict[str, Any] = {}
    warnings: list[str] = []
    files: list[Path] = []
    figures: dict[str, Any] = {}
    for arm in study.arms:
        t = _first_model_trial(arm)
        if t is None:
            media[arm.label] = {"error": "no finished trial with a model.zip"}
            warnings.append(f"No animation or attention map for {arm.label}: no finished trial has a model.zip.")
            continue
        try:
            log(f"replaying an evaluation episode of {arm.label} (seed {t.seed})")
            cfg = (t.config or {}).get("config") or study.config
            ev = t.evaluation or {}
            ep_seed = int(ev.get("seeds", [cfg.get("eval", {}).get("first_seed", 1_000_000)])[0])
            deterministic = bool(ev.get("deterministic", cfg.get("eval", {}).get("deterministic", True)))
            model = load_model(t.model_path)
            # the trial's own thread count: with another, some kernels round otherwise and the
            # replayed race is not the one evaluation.json recorded
            with threads(TrialFolder(t.folder).torch_threads()):
                ep = play_episode(model, cfg, ep_seed, deterministic)
            rec: dict[str, Any] = {
                "trial": t.rel_folder, "model_seed": t.seed, "episode_seed": ep_seed,
                "deterministic": deterministic, "steps": ep.steps, "return": ep.episode_return,
                "survival_s": ep.survival_s, "termination_reason": ep.termination_reason,
                "sam_layers": ep.sam_names,
            }
            recorded = next((e for e in t.episodes if int(e.get("seed", -1)) == ep_seed), None)
            if recorded is not None:
                rec["evaluation_steps"] = int(recorded["steps"])
                rec["evaluation_return"] = float(recorded["episode_return"])
                rec["matches_evaluation"] = (int(recorded["steps"]) == ep.steps and math.isclose(
                    float(recorded["episode_return"]), ep.episode_return, rel_tol=1e-6, abs_tol=1e-6))
                if not rec["matches_evaluation"]:
                    warnings.append(
                        f"The replayed episode of {arm.label} (seed {t.seed}, race {ep_seed}) ran "
                        f"{ep.steps} steps, return {ep.episode_return:.3f}; evaluation.json recorded "
                        f"{recorded['steps']} steps, return {float(recorded['episode_return']):.3f}."
                    )
            gif = out / f"episode_{arm.folder}.gif"
            rec["gif"] = write_gif(ep, gif, arm.label)
            files.append(gif)
            if ep.sam_names and ep.frames:
                idx = pick_frames(len(ep.frames), 3)
                fig, meta = attention_figure(
                    arm.label, [ep.frames[i] for i in idx], [ep.attention[i] for i in idx], ep.sam_names,
                    [ep.times_s()[i] for i in idx],
                    subtitle=f" (trial seed {t.seed}, evaluation race {ep_seed})",
                )
                png = out / f"attention_{arm.folder}.png"
                save(fig, png)
                meta["file"] = png.name
                figures[f"attention:{arm.label}"] = meta
                rec["attention"] = png.name
                files.append(png)
            media[arm.label] = rec
        except Exception as exc:
            first = first_line(exc)
            media[arm.label] = {"error": f"{type(exc).__name__}: {first}", "trial": t.rel_folder}
            warnings.append(f"No animation or attention map for {arm.label}: {type(exc).__name__}: {first}")
    return media, warnings, files, figures



def record_media(study: str | Path, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Replay one evaluation episode per arm into ``STUDY/media/`` and write ``media.json``."""
    data = load_study(study)
    out = data.path / MEDIA_DIR
    if out.is_dir():
        shutil.rmtree(out)  # one recording at a time: no GIF of an earlier recording left over
    out.mkdir(parents=True)
    arms, warnings, files, figures = _replay(data, out, log or (lambda _msg: None))
    record = {"format": MEDIA_FORMAT, "arms": arms, "figures": figures, "warnings": warnings,
              "files": sorted(f.name for f in files)}
    atomic_write_json(out / MEDIA_FILE, record)
    return record


def read_media(study: StudyData) -> dict[str, Any] | None:
    """``media.json`` of the study (``None``: not recorded, or unreadable)."""
    rec = read_json(study.path / MEDIA_DIR / MEDIA_FILE)
    if not isinstance(rec, dict) or rec.get("format") != MEDIA_FORMAT or not isinstance(rec.get("arms"), dict):
        return None
    return rec


def media_outdated(study: StudyData) -> bool:
    """True when an arm that now has a finished model has no recorded episode (or none yet)."""
    rec = read_media(study)
    if rec is None:
        return True
    for arm in study.arms:
        got = rec["arms"].get(arm.label)
        if not isinstance(got, dict) or ("error" in got and _first_model_trial(arm) is not None):
            return True
    return False


def copy_media(study: StudyData, record: dict[str, Any], out: Path) -> list[Path]:
    """Copy the recorded files into the report folder ``out`` (byte for byte)."""
    src = study.path / MEDIA_DIR
    copied = []
    for name in record.get("files", []):
        if (src / name).is_file() and Path(name).name == name:
            out.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / name, out / name)
            copied.append(out / name)
    return copied


__all__ = ["MEDIA_DIR", "MEDIA_FILE", "copy_media", "media_command", "media_outdated", "read_media",
           "record_media"]
