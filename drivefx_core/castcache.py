"""bf16 weight casts made once per rollout instead of once per rollout step (exact).

``torch.autocast`` casts every fp32 weight to bf16 on each forward and keeps the
casts only until the outermost autocast context exits. DrivefxExtractor's bf16
forward is such a context, so during a rollout every step casts all the weights
again: for resnet18 (11M parameters) that was about half of the policy's batch-2
forward (docs/performance.md, "The rollout").

The weights do not change during a rollout, so :class:`RolloutCastCache` holds an
outer ``torch.autocast(enabled=False)`` context from the start of each rollout to
its end: autocast then keeps its cache between steps, and clears it when the
outer context exits, before the update changes the weights. The casts are the
same casts of the same weights, so actions, values and log-probabilities are
bit-identical (``tests/test_castcache.py`` trains with and without it and
compares every parameter). Nothing is held for fp32 extractors.
"""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3.common.callbacks import BaseCallback


def uses_bf16(model: Any) -> bool:
    """Whether ``model``'s features extractor runs its forward under bf16 autocast."""
    extractor = getattr(model.policy, "features_extractor", None)
    return getattr(extractor, "precision", None) == "bf16"


class RolloutCastCache(BaseCallback):
    """SB3 callback: autocast's weight-cast cache lives from each rollout's start to its end.

    Released at the rollout's end, at the end of training, and by :meth:`release`
    (the harness calls it in a ``finally``, so an exception inside a rollout
    cannot leave the cache held into a later update).
    """

    def __init__(self) -> None:
        super().__init__()
        self._held: Any = None

    def _on_rollout_start(self) -> None:
        self.release()
        if uses_bf16(self.model):
            self._held = torch.autocast(self.model.device.type, enabled=False)
            self._held.__enter__()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.release()

    def _on_training_end(self) -> None:
        self.release()

    @property
    def holding(self) -> bool:
        """True between a rollout's start and its end (bf16 extractors only)."""
        return self._held is not None

    def release(self) -> None:
        """Exit the outer context (autocast clears its cache); a no-op when nothing is held."""
        held, self._held = self._held, None
        if held is not None:
            held.__exit__(None, None, None)


__all__ = ["RolloutCastCache", "uses_bf16"]
