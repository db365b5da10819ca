"""Cost of an extractor: parameters and FLOPs, measured not assumed."""

from __future__ import annotations

import inspect
import os
from typing import Any

import torch
from torch import nn

#: the cache file of :func:`paper_parameters`, in drivefx's cache folder
PARAMS_CACHE_FILE = "params.json"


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


def _code_stamp(factory: Any) -> list[Any] | None:
    """Where ``factory``'s code is and the state of that file (None: unknown, never cached)."""
    obj = factory if inspect.isroutine(factory) or inspect.isclass(factory) else type(factory)
    try:
        path = inspect.getsourcefile(obj)
        st = os.stat(path) if path else None
    except (TypeError, OSError):
        return None
    return [path, st.st_mtime_ns, st.st_size] if st else None


def paper_parameters(spec: Any, count: Any) -> int:
    """``count(spec.name)``, the extractor's parameters at the paper's input, remembered.

    ``drivefx list-extractors`` builds every registered network to count it, about 10 s
    for the 17 built-ins on 2 cores; the count is kept in ``$DRIVEFX_CACHE_DIR/params.json``
    under the extractor's name, its plugin's distribution and version, torch's version and
    the path, modification time and size of the file that holds its factory: a new version
    or an edited plugin file is counted again. A factory whose file is unknown is counted
    every time.
    """
    from drivefx_core.runtime.cache import cache_dir, read_cache, write_cache_entry

    stamp = _code_stamp(spec.factory)
    if stamp is None:
        return int(count(spec.name))
    key = repr([spec.name, spec.distribution, spec.version, torch.__version__, *stamp])
    path = cache_dir() / PARAMS_CACHE_FILE
    entry = read_cache(path).get(key)
    if isinstance(entry, dict) and isinstance(entry.get("params"), int):
        return entry["params"]
    n = int(count(spec.name))
    write_cache_entry(path, key, {"params": n})
    return n
