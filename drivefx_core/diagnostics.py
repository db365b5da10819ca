"""Learning diagnostics: does the extractor see, get gradient, and move, while PPO trains?

A flat learning curve is a question, not a finding (issue #24): the arm may be
blind (features equal across frames), dead (no gradient reaches its layers),
frozen (gradient but no update), dormant (units that never fire; Sokar et al.
2023, "The Dormant Neuron Phenomenon in Deep Reinforcement Learning"), or the
policy may simply not change (PPO's KL and clip fraction). :class:`LearningDiagnostics`
measures each of these once per rollout, from the trial's own network and data:

- at the end of each rollout, on ``frames`` observations evenly spaced through
  the rollout buffer, in eval mode without gradient (what the rollout's actions
  came from): the feature spread across frames and the mean absolute feature
  (:func:`drivefx_core.signalcheck.feature_spread`), and the fraction of dormant
  units of every activation layer (a channel whose mean absolute activation is
  at most ``tau`` times the layer's mean; ``tau = 0.025``);
- after each update (at the next rollout's start, or the end of training): every
  trainable layer's gradient norm over its weight norm (the last minibatch's
  gradient, after SB3's clipping) and its update norm over its weight norm (the
  whole update's change of the weights); PPO's ``approx_kl`` and ``clip_fraction``.

They go to SB3's logger (``diag/...`` keys: TensorBoard and progress.csv) and to
two small CSV files (a trial's are named by :mod:`drivefx_core.trialfolder`):
one row per update (``summary``), and every layer every ``layer_every`` updates
and at the last (``layers``). Nothing here changes training: no RNG is drawn, BatchNorm
statistics are not updated (eval mode, no gradient) and no gradient is touched
(a test trains with and without it and compares the evaluation byte for byte).
"""

from __future__ import annotations

import csv
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from torch import nn

from drivefx_core.signalcheck import feature_spread, trainable_layers

#: a unit is dormant when its mean |activation| is at most TAU x its layer's mean (Sokar et al.)
TAU: float = 0.025
_ACTIVATIONS = (nn.ReLU, nn.ReLU6, nn.Hardswish, nn.SiLU, nn.GELU, nn.ELU, nn.LeakyReLU, nn.Mish)

SUMMARY_FIELDS = (
    "timesteps", "update", "grad_ratio_min", "grad_ratio_median", "grad_ratio_first",
    "update_ratio_min", "update_ratio_median", "update_ratio_first", "min_grad_layer",
    "feature_spread", "feature_scale", "dormant_fraction", "approx_kl", "clip_fraction",
    "explained_variance", "std",
)
LAYER_FIELDS = ("timesteps", "update", "layer", "grad_ratio", "update_ratio", "weight_norm")


def _norm(tensors: Sequence[torch.Tensor]) -> float:
    return math.sqrt(sum(float((t.detach().float() ** 2).sum()) for t in tensors))


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else float("nan")


def _round(v: Any) -> Any:
    return float(f"{v:.5g}") if isinstance(v, float) and math.isfinite(v) else v


class LearningDiagnostics(BaseCallback):
    """SB3 callback: per-update learning diagnostics of the features extractor (module docstring).

    :param summary: the CSV file of one row per update (None: logger only).
    :param layers: the CSV file of per-layer rows (None: none).
    :param frames: rollout observations the feature statistics are measured on.
    :param layer_every: per-layer rows every this many updates (and at the last).
    :param tau: the dormancy threshold, relative to the layer's mean activation.
    """

    def __init__(self, summary: str | Path | None = None, layers: str | Path | None = None,
                 frames: int = 64, layer_every: int = 16, tau: float = TAU) -> None:
        super().__init__()
        self.summary = Path(summary) if summary is not None else None
        self.layers = Path(layers) if layers is not None else None
        self.frames = int(frames)
        self.layer_every = max(1, int(layer_every))
        self.tau = float(tau)
        self._before: dict[str, list[torch.Tensor]] | None = None
        self._seen: dict[str, float] = {}
        self._update = 0
        self.rows: list[dict[str, Any]] = []

    # -- the files: an attempt resumed at step k keeps the rows up to k
    def _on_training_start(self) -> None:
        now = int(self.model.num_timesteps)
        for path, fields in ((self.summary, SUMMARY_FIELDS), (self.layers, LAYER_FIELDS)):
            if path is None:
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            if not path.is_file():
                continue
            with path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if _int(r.get("timesteps")) <= now]
            self._write(path, fields, rows, mode="w")
            if path == self.summary and rows:
                self._update = max(_int(r.get("update")) for r in rows)

    def _write(self, path: Path, fields: Sequence[str], rows: Sequence[dict[str, Any]], mode: str = "a") -> None:
        new = mode == "w" or not path.is_file()
        with path.open(mode if not new else "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows([{k: _round(v) for k, v in r.items()} for r in rows])

    # -- before an update: what the rollout's network saw
    def _on_rollout_end(self) -> None:
        policy = self.model.policy
        ext = policy.features_extractor
        obs = self.model.rollout_buffer.observations
        flat = obs.reshape(-1, *obs.shape[2:])
        idx = np.linspace(0, len(flat) - 1, min(self.frames, len(flat))).astype(int)
        x = torch.as_tensor(np.array(flat[idx])).to(policy.device)
        acts: dict[str, list[float]] = {}
        hooks = [m.register_forward_hook(self._dormancy_hook(name, acts))
                 for name, m in ext.named_modules() if isinstance(m, _ACTIVATIONS)]
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            with torch.no_grad():
                features = policy.extract_features(x, ext)
        finally:
            for h in hooks:
                h.remove()
            policy.set_training_mode(was_training)
        units = sum(len(v) for v in acts.values())
        dormant = sum(sum(1 for s in v if s <= self.tau) for v in acts.values())
        self._seen = {
            "feature_spread": feature_spread(features),
            "feature_scale": float(features.float().abs().mean()),
            "dormant_fraction": dormant / units if units else float("nan"),
        }
        self._before = {name: [p.detach().clone() for p in params] for name, params in trainable_layers(ext)}

    def _dormancy_hook(self, name: str, acts: dict[str, list[float]]) -> Any:
        def hook(_module: nn.Module, _inputs: Any, output: Any) -> None:
            if not isinstance(output, torch.Tensor) or output.dim() < 2:
                return
            a = output.detach().float().abs()
            per_unit = a.mean(dim=[d for d in range(a.dim()) if d != 1])  # channels (or features)
            mean = float(per_unit.mean())
            # a module applied several times (torchvision's resnet reuses its ReLU) counts each call
            key = f"{name}#{sum(1 for k in acts if k.split('#')[0] == name)}"
            acts[key] = [float(s) / mean if mean > 0 else 0.0 for s in per_unit]
        return hook

    # -- after an update: how the network moved
    def _on_rollout_start(self) -> None:
        if self._before is not None:
            self._after_update()

    def _on_training_end(self) -> None:
        if self._before is not None:
            self._after_update(last=True)

    def _after_update(self, last: bool = False) -> None:
        ext = self.model.policy.features_extractor
        self._update += 1
        layers = []
        for name, params in trainable_layers(ext):
            w = _norm(params)
            grads = [p.grad for p in params if p.grad is not None]
            before = self._before.get(name) if self._before else None
            moved = (_norm([p.detach() - b for p, b in zip(params, before, strict=True)]) if before is not None
                     else float("nan"))
            layers.append({"layer": name, "weight_norm": w,
                           "grad_ratio": _norm(grads) / w if w > 0 else float("nan"),
                           "update_ratio": moved / w if w > 0 else float("nan")})
        self._before = None
        logged = self.model.logger.name_to_value
        grads = [r["grad_ratio"] for r in layers]
        moves = [r["update_ratio"] for r in layers]
        worst = min(layers, key=lambda r: r["grad_ratio"] if math.isfinite(r["grad_ratio"]) else math.inf,
                    default=None)
        row = {
            "timesteps": int(self.model.num_timesteps), "update": self._update,
            "grad_ratio_min": min(grads, default=float("nan")), "grad_ratio_median": _median(grads),
            "grad_ratio_first": grads[0] if grads else float("nan"),
            "update_ratio_min": min(moves, default=float("nan")), "update_ratio_median": _median(moves),
            "update_ratio_first": moves[0] if moves else float("nan"),
            "min_grad_layer": worst["layer"] if worst else "",
            **self._seen,
            "approx_kl": _float(logged.get("train/approx_kl")),
            "clip_fraction": _float(logged.get("train/clip_fraction")),
            "explained_variance": _float(logged.get("train/explained_variance")),
            "std": _float(logged.get("train/std")),
        }
        self.rows.append(row)
        for key in ("grad_ratio_min", "grad_ratio_median", "grad_ratio_first", "update_ratio_median",
                    "update_ratio_first", "feature_spread", "feature_scale", "dormant_fraction"):
            if key in row and math.isfinite(row[key]):
                self.logger.record(f"diag/{key}", row[key])
        if self.summary is not None:
            self._write(self.summary, SUMMARY_FIELDS, [row])
        if self.layers is not None and (last or self._update % self.layer_every == 1 or self.layer_every == 1):
            self._write(self.layers, LAYER_FIELDS,
                        [{"timesteps": row["timesteps"], "update": self._update, **r} for r in layers])

    def _on_step(self) -> bool:
        return True


def _float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _int(v: Any) -> int:
    try:
        return int(float(v))
    except (TypeError, ValueError):
        return 0


__all__ = ["LAYER_FIELDS", "SUMMARY_FIELDS", "TAU", "LearningDiagnostics"]
