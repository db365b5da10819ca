"""train.allocator: 'keep' makes freed large blocks reusable (no fresh pages), 'system' leaves glibc alone."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from drivefx_core.config import load_config
from drivefx_core.errors import ConfigError

# Allocates and frees a 64 MB tensor (above glibc's largest mmap threshold) 24 times, each
# time touching every page (torch asks for no huge pages, unlike numpy), and prints each
# allocation's minor page faults.
FAULTS = """
import json, resource, sys
import torch
from drivefx_core.allocator import apply_allocator
took = apply_allocator(sys.argv[1])
def once():
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = torch.empty(16_000_000); a.fill_(1.0); del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
print(json.dumps({"took": took, "faults": [once() for _ in range(24)]}))
"""
BLOCK_PAGES = 64_000_000 // 4096


def faults(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's behaviour is glibc's")
def test_keep_reuses_freed_memory_and_system_does_not():
    system, keep = faults("system"), faults("keep")
    assert system["took"] is False and keep["took"] is True
    # system: every array is a fresh mapping, each page faulted in again
    assert all(f > 0.8 * BLOCK_PAGES for f in system["faults"]), system
    # keep: the heap grows while no freed block fits (torch's aligned request is a few
    # bytes larger than the block it freed, so the first few allocations may extend the
    # heap: at most 7 on 80 runs here, CI saw one such growth inside a 5-allocation
    # window), then every allocation reuses freed pages as they are.
    fresh = [f > 0.05 * BLOCK_PAGES for f in keep["faults"]]
    assert not any(fresh[12:]), keep
    assert sum(fresh) <= 8, keep


def test_an_unknown_allocator_is_refused_in_one_line():
    with pytest.raises(ConfigError) as err:
        load_config(sets=["train.allocator=jemalloc"])
    msg = str(err.value)
    assert "train.allocator='jemalloc'" in msg and "'keep'" in msg and "\n" not in msg


def test_the_default_keeps_memory():
    assert load_config().train.allocator == "keep"
