"""The executor protocol and the local executor: trials one after another in this process."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

from drivefx_core.trial import TrialResult, TrialSpec, run_trial


class Executor(Protocol):
    """Runs trials. Each must be run with :func:`drivefx_core.trial.run_trial` (same folders)."""

    def run(
        self, specs: Sequence[TrialSpec], on_result: Callable[[TrialResult], None] | None = None
    ) -> list[TrialResult]: ...


class LocalExecutor:
    """Run trials one after another in this process."""

    def run(
        self, specs: Sequence[TrialSpec], on_result: Callable[[TrialResult], None] | None = None
    ) -> list[TrialResult]:
        results = []
        for spec in specs:
            res = run_trial(spec)
            results.append(res)
            if on_result is not None:
                on_result(res)
        return results


__all__ = ["Executor", "LocalExecutor"]
