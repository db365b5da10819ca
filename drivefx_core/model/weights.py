"""Local pretrained weights: find them, read them, fit them to a grey input.

Nothing here downloads. Weights come from an explicit file (``weights=PATH``),
from ``$DRIVEFX_WEIGHTS_DIR``, or from a library cache the spec names (e.g.
torchvision's ``$TORCH_HOME/hub/checkpoints``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn

from drivefx_core.errors import WeightsError, first_line
from drivefx_core.spec import ExtractorSpec

WEIGHTS_DIR_ENV = "DRIVEFX_WEIGHTS_DIR"


def candidate_files(spec: ExtractorSpec) -> list[Path]:
    """Every file drivefx tries for ``spec``'s pretrained weights, in order."""
    assert spec.pretrained is not None
    out: list[Path] = []
    root = os.environ.get(WEIGHTS_DIR_ENV)
    if root:
        names = spec.pretrained.file_names or (
            f"{spec.name.replace('/', '_')}.safetensors",
            f"{spec.name.replace('/', '_')}.pth",
        )
        out += [Path(root) / n for n in names]
    out += [Path(p) for p in spec.pretrained.candidates()]
    return out


def locate_weights(spec: ExtractorSpec, explicit: str | os.PathLike | None = None) -> Path:
    """The weights file to load for ``spec``, or a :class:`WeightsError` saying where we looked."""
    if spec.pretrained is None:
        raise WeightsError(
            f"extractor {spec.name!r} has no pretrained weights; drop pretrained=True / --pretrained."
        )
    if explicit is not None:
        path = Path(explicit).expanduser()
        if not path.is_file():
            raise WeightsError(
                f"weights file {str(path)!r} for {spec.name!r} does not exist; pass the path of a "
                ".safetensors or torch state-dict file."
            )
        return path
    tried = candidate_files(spec)
    for path in tried:
        if path.is_file():
            return path
    where = ", ".join(str(p) for p in tried) or "nowhere (no cache known)"
    raise WeightsError(
        f"no {spec.pretrained.tag} weights for {spec.name!r} ({spec.pretrained.source}); looked in: "
        f"{where}. Put the file there, set {WEIGHTS_DIR_ENV}, or pass weights=PATH (--set "
        "extractor.weights=PATH); drivefx never downloads."
    )


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a state dict from a ``.safetensors`` file or a ``torch.save`` file (weights only)."""
    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path), device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = first_line(exc)
        if "weights_only" in str(exc) or "Weights only load failed" in first:
            # torch's advice (weights_only=False) would run code from the file: never pass it on
            first = "it holds Python objects besides tensors, which drivefx never unpickles"
        raise WeightsError(
            f"weights file {str(path)!r} could not be read ({type(exc).__name__}: "
            f"{first[:200]}); it is corrupt or not a state dict: "
            "re-export it with torch.save(model.state_dict()) or safetensors."
        ) from None
    # checkpoints often nest the weights
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(
            f"weights file {str(path)!r} does not hold a state dict of tensors; re-export it "
            "with torch.save(model.state_dict())."
        )
    return state


def adapt_first_conv(weight: torch.Tensor, in_channels: int) -> torch.Tensor:
    """Fit an RGB conv kernel to ``in_channels`` inputs, as timm's ``adapt_input_conv``.

    One channel: the RGB kernels are summed (a grey frame g gives exactly the
    response the RGB net gives to (g, g, g)). More channels: the RGB kernels are
    tiled and scaled by 3 / in_channels so activations keep their magnitude.
    """
    if weight.shape[1] == in_channels:
        return weight
    if weight.shape[1] != 3:
        raise WeightsError(
            f"cannot adapt a first conv with {weight.shape[1]} input channels to {in_channels}"
        )
    if in_channels == 1:
        return weight.sum(dim=1, keepdim=True)
    reps = math.ceil(in_channels / 3)
    return weight.repeat(1, reps, 1, 1)[:, :in_channels] * (3.0 / in_channels)


def load_pretrained(
    module: nn.Module, spec: ExtractorSpec, in_channels: int, path: Path
) -> None:
    """Load the weights at ``path`` into the freshly built backbone ``module``."""
    assert spec.pretrained is not None
    state = read_state_dict(path)
    state = {
        k: v for k, v in state.items() if not any(k.startswith(p) for p in spec.pretrained.drop_prefixes)
    }
    first = spec.pretrained.first_conv
    if first and first in state:
        state[first] = adapt_first_conv(state[first], in_channels)
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        detail = []
        if missing:
            detail.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            detail.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if wrong:
            k = wrong[0]
            detail.append(f"shape mismatch at {k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}")
        raise WeightsError(
            f"weights file {str(path)!r} does not fit {spec.name!r}: {'; '.join(detail)}. "
            f"Use the {spec.pretrained.source} weights for this architecture."
        )
    module.load_state_dict(state, strict=True)
