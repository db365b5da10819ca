"""The optimizer speed option: SB3's Adam or torch's fused Adam (project issue #5).

SB3 builds ``torch.optim.Adam(params, lr, eps=1e-5)``. On CPU torch then runs
its per-parameter loop: for every parameter tensor about ten element-wise
passes (``lerp_``, ``mul_``, ``addcmul_``, ``sqrt``, ``div``, ``addcdiv_``...).
For an extractor with a few million parameters that is a third of the PPO
update at batch 64 (nature_cnn: 3.7M parameters, 17 ms of a 52 ms minibatch
with bf16 convolutions, profiled). ``Adam(fused=True)`` (torch >= 2.4 on CPU,
and CUDA) does the same update in one pass per tensor.

``fused_adam`` is a drivefx speed option like ``precision``: ``False`` (default,
SB3 as it is), ``True``, or ``"auto"``, which times the optimizer step over
the extractor's parameters both ways and keeps fused Adam only when it is
clearly faster (cached like the other decisions, in ``$DRIVEFX_CACHE_DIR``).
**Numerics:** the same Adam update, with float rounding in another order.
:func:`optimizer_kwargs` always keeps SB3's ``eps=1e-5``: handing SB3 any
``optimizer_kwargs`` drops its own default (1e-8 would silently apply).
"""

from __future__ import annotations

from typing import Any

from drivefx_core.options import FUSED_ADAM_VALUES, check_fused_adam

#: SB3's Adam epsilon (``ActorCriticPolicy`` sets it when given no optimizer_kwargs).
SB3_ADAM_EPS = 1e-5


def optimizer_kwargs(fused: bool) -> dict[str, Any] | None:
    """SB3 ``policy_kwargs["optimizer_kwargs"]``: None (SB3's own) or fused Adam with SB3's eps."""
    return {"eps": SB3_ADAM_EPS, "fused": True} if fused else None


__all__ = ["FUSED_ADAM_VALUES", "SB3_ADAM_EPS", "check_fused_adam", "optimizer_kwargs"]
