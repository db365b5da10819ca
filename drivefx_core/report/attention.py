"""Spatial-attention maps of a trained policy, captured with forward hooks.

Any module whose class is named ``SpatialAttention`` counts (core imports no
plugin): sam_msnet's returns its attention map ``(B, 1, H, W)`` in [0, 1] from
``forward``, so a forward hook sees the map of every observation the policy
acts on. Maps are upsampled to the frame size for the overlays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from drivefx_core.report.figures import DPI, Figure, figure_meta

SAM_CLASS_NAME = "SpatialAttention"


def sam_modules(module: Any) -> list[tuple[str, Any]]:
    """``(qualified name, module)`` of every ``SpatialAttention`` inside ``module``."""
    return [(n, m) for n, m in module.named_modules() if type(m).__name__ == SAM_CLASS_NAME]


def short_name(name: str) -> str:
    """``backbone.branches.k3.0.sam`` -> ``k3 block 1``."""
    parts = [p for p in name.split(".") if p not in ("backbone", "branches", "sam")]
    out = []
    for p in parts:
        out.append(f"block {int(p) + 1}" if p.isdigit() else p)
    return " ".join(out) or name


class AttentionRecorder:
    """Keep the latest map of every SAM module while the context is open.

    >>> with AttentionRecorder(model.policy.pi_features_extractor) as rec:
    ...     model.predict(obs)
    ...     maps = rec.latest()   # {name: (H, W) float32}, first item of the batch
    """

    def __init__(self, module: Any) -> None:
        self.modules = sam_modules(module)
        self.names = [n for n, _ in self.modules]
        self._latest: dict[str, np.ndarray] = {}
        self._handles: list[Any] = []

    def __enter__(self) -> AttentionRecorder:
        for name, m in self.modules:
            self._handles.append(m.register_forward_hook(self._hook(name)))
        return self

    def __exit__(self, *exc: Any) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def _hook(self, name: str):
        def hook(_module: Any, _inputs: Any, output: Any) -> None:
            a = output.detach().float().cpu().numpy()
            self._latest[name] = a[0, 0] if a.ndim == 4 else np.squeeze(a)

        return hook

    def latest(self) -> dict[str, np.ndarray]:
        out = dict(self._latest)
        self._latest.clear()
        return out


def upsample(a: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Bilinear resize of a 2-D map to ``shape`` (H, W)."""
    import torch
    import torch.nn.functional as F

    if tuple(a.shape) == tuple(shape):
        return a.astype(np.float32)
    t = torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)[None, None]
    return F.interpolate(t, size=tuple(int(s) for s in shape), mode="bilinear", align_corners=False)[0, 0].numpy()


def normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = float(a.min()), float(a.max())
    return np.zeros_like(a) if hi - lo < 1e-12 else (a - lo) / (hi - lo)


def pick_frames(n: int, k: int = 3) -> list[int]:
    """``k`` evenly spaced indices of ``n`` frames (fewer when the episode is shorter)."""
    if n <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})


def attention_figure(
    label: str,
    frames: Sequence[np.ndarray],
    maps: Sequence[dict[str, np.ndarray]],
    names: Sequence[str],
    times_s: Sequence[float],
    subtitle: str = "",
) -> tuple[Figure, dict[str, Any]]:
    """Rows: frames of one episode; columns: the observation, then each SAM layer's map over it.

    Each map is shown min-max normalised over its own values (the title gives the
    raw range): SAM maps are sigmoids that often vary little around 0.5.
    """
    cols, rows = 1 + len(names), len(frames)
    fig = Figure(figsize=(1.9 * cols + 0.4, 2.0 * rows + 0.8), dpi=DPI, layout="constrained")
    axes = np.atleast_2d(fig.subplots(rows, cols, squeeze=False))
    map_shapes = {}
    for r, (frame, fmaps, t) in enumerate(zip(frames, maps, times_s, strict=True)):
        h, w = frame.shape
        ax = axes[r, 0]
        ax.imshow(frame, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_ylabel(f"t = {t:.1f} s", fontsize=9)
        if r == 0:
            ax.set_title("observation", fontsize=9)
        for c, name in enumerate(names, start=1):
            ax = axes[r, c]
            ax.imshow(frame, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
            a = fmaps.get(name)
            if a is None:
                ax.text(0.5, 0.5, "no map", transform=ax.transAxes, ha="center")
            else:
                map_shapes[name] = list(a.shape)
                img = ax.imshow(normalise(upsample(a, (h, w))), cmap="jet", alpha=0.5, vmin=0, vmax=1,
                                interpolation="bilinear")
                img.set_gid(f"attention:{name}")
                ax.text(0.02, 0.02, f"a in [{a.min():.2f}, {a.max():.2f}]", transform=ax.transAxes,
                        fontsize=6.5, color="white", va="bottom",
                        bbox={"facecolor": "black", "alpha": 0.5, "pad": 1, "linewidth": 0})
            if r == 0:
                shape = "x".join(str(s) for s in a.shape) if a is not None else "?"
                ax.set_title(f"{short_name(name)} ({shape})", fontsize=9)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"Spatial attention of {label}{subtitle}: each map min-max scaled, "
                 "red = most attended", fontsize=10)
    meta = figure_meta(fig, f"attention:{label}")
    meta.update(arm=label, sam_layers=list(names), frames=len(frames), map_shapes=map_shapes)
    return fig, meta


__all__ = ["AttentionRecorder", "attention_figure", "pick_frames", "sam_modules", "short_name", "upsample"]
