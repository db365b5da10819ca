"""Cost of an extractor: parameters and FLOPs, measured not assumed."""

from __future__ import annotations

import torch
from torch import nn


def count_parameters(module: nn.Module) -> tuple[int, int]:
    """``(total, trainable)`` parameter counts."""
    total = sum(p.numel() for p in module.parameters())
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return total, trainable


@torch.no_grad()
def flops_per_observation(module: nn.Module, obs_shape: tuple[int, ...]) -> int:
    """FLOPs of one forward pass on one observation of ``obs_shape`` (torch's flop counter).

    The counter counts a multiply-add as 2 FLOPs and covers matmuls and convolutions.
    """
    # imported here: it pulls in triton (slow, and it has crashed importing next to a live Ray driver)
    from torch.utils.flop_counter import FlopCounterMode

    was_training = module.training
    module.eval()
    try:
        x = torch.zeros((1, *obs_shape))
        with FlopCounterMode(display=False) as counter:
            module(x)
        return int(counter.get_total_flops())
    finally:
        module.train(was_training)
