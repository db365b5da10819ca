"""Timing on a device: CUDA-synchronised wall time, round-robin timing of candidates, and the
closures that are timed (a PPO-like training step, a batch-1 forward).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from drivefx_core.optim import SB3_ADAM_EPS
from drivefx_core.runtime.machine import resolve_device

# -- timing ---------------------------------------------------------------------------


def synchronize(device: Any) -> None:
    """Wait for ``device``'s queued kernels (CUDA launches return before they run); no-op on CPU."""
    import torch

    dev = resolve_device(device)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)  # that device's queue, not only the current device's


def train_step_fn(module, device: Any, batch_size: int, obs_shape: Sequence[int], seed: int = 0,
                  fused_adam: bool = False) -> Callable[[], None]:
    """A closure doing one PPO-like training step: forward, a linear head, backward, Adam.

    The input is a float batch in [0, 1] (what SB3's ``preprocess_obs`` gives the extractor);
    Adam is SB3's (eps 1e-5), or torch's fused Adam with ``fused_adam``.
    """
    import torch

    dev = resolve_device(device)
    module.to(dev).train()
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand((batch_size, *obs_shape), generator=gen).to(dev)
    head = torch.nn.Linear(module.features_dim, 2).to(dev)
    opt = torch.optim.Adam([*module.parameters(), *head.parameters()], lr=3e-4, eps=SB3_ADAM_EPS,
                           fused=True if fused_adam else None)

    def step() -> None:
        out = head(module(x))
        loss = out.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def time_call(fn: Callable[[], Any], device: Any) -> float:
    """Seconds ``fn()`` takes, synchronising CUDA before and after."""
    synchronize(device)
    t0 = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - t0


def latency_fn(module, obs_shape: Sequence[int], device: Any) -> Callable[[], Any]:
    """A closure doing one batch-1 forward under ``no_grad`` in eval mode."""
    import torch

    dev = resolve_device(device)
    module.to(dev)
    x = torch.rand((1, *obs_shape)).to(dev)

    def fwd() -> Any:
        was = module.training
        module.eval()
        with torch.no_grad():
            out = module(x)
        module.train(was)
        return out

    return fwd


def interleaved(fns: Mapping[str, Callable[[], Any]], repeats: int, device: Any, warmup: int = 1) -> dict[str, list[float]]:
    """Time every fn ``repeats`` times, round-robin (A B C A B C ...), after ``warmup`` calls each.

    Round-robin spreads a noisy neighbour's load over every candidate alike.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(repeats):
        order = list(fns) if r % 2 == 0 else list(reversed(list(fns)))
        for k in order:
            times[k].append(time_call(fns[k], device))
    return times


