"""Replay one evaluation episode of a trained model: frames, attention maps, a small GIF.

The episode is the trial's own evaluation race: its ``model.zip``, its scenario and
env settings (config.json), the first evaluation seed and its deterministic flag,
so its length and return match that episode in ``evaluation.json``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivefx_core.config import Config
from drivefx_core.evaluation import env_options, policy_frequency, termination_reason
from drivefx_core.extractor import loading_saved_model
from drivefx_core.report.attention import AttentionRecorder, normalise, upsample
from drivefx_core.scenarios import get_scenario, make_env

MAX_FRAMES = 60
FRAME_SIZE = 150
CAPTION_H = 16


@dataclass
class Episode:
    seed: int
    policy_frequency: float
    frames: list[np.ndarray] = field(default_factory=list)  # (H, W) uint8: newest frame of a kept observation
    attention: list[dict[str, np.ndarray]] = field(default_factory=list)  # per kept frame: SAM name -> map
    frame_steps: list[int] = field(default_factory=list)  # step index of each kept frame
    stride: int = 1  # frames are kept every `stride` steps
    sam_names: list[str] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    termination_reason: str = "other"

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(sum(self.rewards))

    @property
    def survival_s(self) -> float:
        return self.steps / self.policy_frequency

    def times_s(self) -> list[float]:
        return [i / self.policy_frequency for i in self.frame_steps]

    def keep(self, step: int, frame: np.ndarray, maps: dict[str, np.ndarray], max_kept: int) -> None:
        """Keep every ``stride``-th step; past ``max_kept`` frames the stride doubles (bounded memory)."""
        if step % self.stride:
            return
        self.frames.append(frame)
        self.attention.append(maps)
        self.frame_steps.append(step)
        if len(self.frames) > max_kept:
            self.stride *= 2
            keep = [i for i, s in enumerate(self.frame_steps) if s % self.stride == 0]
            self.frames = [self.frames[i] for i in keep]
            self.attention = [self.attention[i] for i in keep]
            self.frame_steps = [self.frame_steps[i] for i in keep]


def load_model(path: str | Path) -> Any:
    """``PPO.load`` on the CPU inside ``loading_saved_model()`` (pretrained files not needed)."""
    from stable_baselines3 import PPO

    with loading_saved_model():
        return PPO.load(Path(path), device="cpu")


def play_episode(model: Any, config: dict[str, Any], seed: int, deterministic: bool = True,
                 max_steps: int | None = None, max_kept: int = 2 * MAX_FRAMES) -> Episode:
    """Play one episode of the trial's scenario with ``config`` (a Config dict), recording frames.

    Attention maps are recorded when the policy's extractor has ``SpatialAttention`` modules.
    At most ``max_kept`` frames (evenly spaced steps) are kept, however long the episode.
    """
    cfg = Config.from_dict(config)
    env = make_env(cfg.env.scenario, **env_options(cfg.env.stack_size, cfg.env.config))
    try:
        freq = policy_frequency(env, get_scenario(cfg.env.scenario))
        ep = Episode(seed=int(seed), policy_frequency=freq)
        extractor = model.policy.pi_features_extractor
        with AttentionRecorder(extractor) as rec:
            ep.sam_names = list(rec.names)
            obs, info = env.reset(seed=int(seed))
            terminated = truncated = False
            while not (terminated or truncated):
                frame = np.array(obs[-1] if obs.ndim == 3 else obs, dtype=np.uint8, copy=True)
                action, _ = model.predict(obs, deterministic=deterministic)
                ep.keep(len(ep.rewards), frame, rec.latest(), max_kept)
                obs, reward, terminated, truncated, info = env.step(action)
                ep.rewards.append(float(reward))
                if max_steps is not None and len(ep.rewards) >= max_steps:
                    break
        ep.termination_reason = termination_reason(info, terminated, truncated)
        return ep
    finally:
        env.close()


def frame_indices(n: int, max_frames: int = MAX_FRAMES) -> list[int]:
    """At most ``max_frames`` evenly spaced indices of ``n`` frames, first and last included."""
    if n <= max_frames:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, max_frames)})


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    mode = "L" if img.ndim == 2 else "RGB"
    return np.asarray(Image.fromarray(img, mode).resize((size, size), Image.BILINEAR))


def _overlay(frame: np.ndarray, maps: dict[str, np.ndarray]) -> np.ndarray:
    """RGB: the grey frame blended 50/50 with the mean SAM map (upsampled, min-max scaled, jet)."""
    from matplotlib import colormaps

    h, w = frame.shape
    a = normalise(np.mean([upsample(m, (h, w)) for m in maps.values()], axis=0))
    heat = (colormaps["jet"](a)[..., :3] * 255).astype(np.float32)
    grey = np.repeat(frame[..., None].astype(np.float32), 3, axis=2)
    return (0.5 * grey + 0.5 * heat).clip(0, 255).astype(np.uint8)


def compose_frame(ep: Episode, i: int, label: str, size: int = FRAME_SIZE) -> np.ndarray:
    """One GIF frame: the observation (and, with SAM, its attention overlay) over a caption."""
    from PIL import Image, ImageDraw

    panels = [np.repeat(_resize(ep.frames[i], size)[..., None], 3, axis=2)]
    if ep.attention and ep.attention[i]:
        panels.append(_resize(_overlay(ep.frames[i], ep.attention[i]), size))
    top = np.concatenate(panels, axis=1)
    canvas = Image.new("RGB", (top.shape[1], top.shape[0] + CAPTION_H), (0, 0, 0))
    canvas.paste(Image.fromarray(top), (0, 0))
    draw = ImageDraw.Draw(canvas)
    step = ep.frame_steps[i]
    draw.text((3, top.shape[0] + 2), f"{label}  t={step / ep.policy_frequency:.1f}s  "
              f"R={sum(ep.rewards[:step]):.1f}", fill=(255, 255, 255))
    return np.asarray(canvas)


def write_gif(ep: Episode, path: str | Path, label: str, max_frames: int = MAX_FRAMES,
              size: int = FRAME_SIZE) -> dict[str, Any]:
    """Write the episode as a looping GIF (real-time pace); returns what it holds."""
    import imageio.v2 as imageio

    idx = frame_indices(len(ep.frames), max_frames)
    frames = [compose_frame(ep, i, label, size) for i in idx]
    steps = [ep.frame_steps[i] for i in idx]
    stride = (steps[-1] - steps[0]) / (len(steps) - 1) if len(steps) > 1 else 1.0
    duration_ms = max(20, int(round(1000.0 * stride / ep.policy_frequency)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, format="GIF", duration=duration_ms, loop=0)
    h, w = frames[0].shape[:2] if frames else (0, 0)
    return {"file": path.name, "frames": len(frames), "size_px": [int(w), int(h)],
            "frame_ms": duration_ms, "episode_steps": ep.steps, "attention_panel": bool(ep.sam_names)}


__all__ = ["Episode", "compose_frame", "frame_indices", "load_model", "play_episode", "write_gif"]
