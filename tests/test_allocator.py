"""train.allocator: 'keep' makes freed large blocks reusable (no fresh pages), 'system' leaves glibc alone."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from drivefx_core.config import load_config
from drivefx_core.errors import ConfigError

# Allocates and frees a 64 MB tensor (above glibc's largest mmap threshold) 8 times, each
# time touching every page (torch asks for no huge pages, unlike numpy), and prints the minor page faults of the last 5.
FAULTS = """
import json, resource, sys
import torch
from drivefx_core.allocator import apply_allocator
took = apply_allocator(sys.argv[1])
def once():
    a = torch.empty(16_000_000); a.fill_(1.0); del a
for _ in range(3):  # the heap settles in (two blocks may alternate)
    once()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    once()
print(json.dumps({"took": took, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0}))
"""


def faults(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's behaviour is glibc's")
def test_keep_reuses_freed_memory_and_system_does_not():
    system, keep = faults("system"), faults("keep")
    pages = 5 * 64_000_000 // 4096
    assert system["took"] is False and keep["took"] is True
    # system: every array is a fresh mapping, each page faulted in again
    assert system["faults"] > 0.8 * pages, system
    # keep: the freed block is reused as it is
    assert keep["faults"] < 0.05 * pages, keep


def test_an_unknown_allocator_is_refused_in_one_line():
    with pytest.raises(ConfigError) as err:
        load_config(sets=["train.allocator=jemalloc"])
    msg = str(err.value)
    assert "train.allocator='jemalloc'" in msg and "'keep'" in msg and "\n" not in msg


def test_the_default_keeps_memory():
    assert load_config().train.allocator == "keep"
