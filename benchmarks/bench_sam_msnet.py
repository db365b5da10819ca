#!/usr/bin/env python
"""sam_msnet's optimised blocks against the paper's formula in plain PyTorch ops, one run.

    .venv/bin/python benchmarks/bench_sam_msnet.py [--repeats 5] [--batch 64]

Both networks have the same weights (the reference is built from the same
modules) and compute the same function; the reference block is the textbook
version of section 2.3::

    f = conv(x); a = sigmoid(conv7([mean_c f; max_c f])); y = maxpool(relu(f + f * a))

with ``torch.max(f, 1)``, ``nn.MaxPool2d`` on NCHW tensors and autograd's own
backward. Timed: a PPO-sized training step (forward, a linear head, backward,
Adam) at batch 64 on 1x150x150 images, in fp32 NCHW (SB3's defaults), bf16
autocast NCHW and bf16 + channels_last, all round-robin after a warm-up;
medians and ratios against the reference in fp32.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from drivefx_core.speed import interleaved  # noqa: E402
from drivefx_plugins import sam_msnet  # noqa: E402


class ReferenceBlock(nn.Module):
    """The paper's block in plain autograd ops, sharing ``block``'s parameters."""

    def __init__(self, block: sam_msnet.SamBlock) -> None:
        super().__init__()
        self.conv, self.sam = block.conv, block.sam
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.conv(x)
        if self.sam is None:
            return self.pool(torch.relu(f))
        pooled = torch.cat([f.mean(1, keepdim=True), torch.max(f, 1, keepdim=True)[0]], 1)
        a = torch.sigmoid(self.sam.conv(pooled))
        return self.pool(torch.relu(f + f * a))


def networks() -> dict[str, nn.Module]:
    """``{"reference": ..., "drivefx": ...}`` with the same weights."""
    torch.manual_seed(0)
    fast = sam_msnet.SamMsNet(1, 256, height=150, width=150, **sam_msnet.DEFAULTS)
    ref = sam_msnet.SamMsNet(1, 256, height=150, width=150, **sam_msnet.DEFAULTS)
    ref.load_state_dict(fast.state_dict())
    for name, branch in ref.branches.items():
        ref.branches[name] = nn.Sequential(*(ReferenceBlock(b) for b in branch))
    return {"reference": ref, "drivefx": fast}


def step_fn(net: nn.Module, precision: str, channels_last: bool, batch: int):
    head = nn.Linear(256, 2)
    opt = torch.optim.Adam([*net.parameters(), *head.parameters()], lr=1e-4, eps=1e-5)
    x = torch.rand(batch, 1, 150, 150, generator=torch.Generator().manual_seed(1))
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)

    def step() -> None:
        with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
            features = net(x)
        loss = head(features.float()).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args(argv)
    settings = {"fp32": ("fp32", False), "bf16": ("bf16", False), "bf16+channels_last": ("bf16", True)}
    fns = {}
    for label, (precision, cl) in settings.items():
        for which, net in networks().items():
            fns[(which, label)] = step_fn(net, precision, cl, args.batch)
    times = interleaved({f"{w} {s}": f for (w, s), f in fns.items()}, args.repeats, "cpu", warmup=1)
    base = statistics.median(times["reference fp32"])
    print(f"batch {args.batch}, {args.repeats} repeats, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; obs/s (median) and x reference fp32")
    print(f"{'setting':<22}{'reference':>22}{'drivefx':>22}")
    for label in settings:
        cells = []
        for which in ("reference", "drivefx"):
            t = statistics.median(times[f"{which} {label}"])
            cells.append(f"{args.batch / t:8.1f} ({base / t:.2f}x)")
        print(f"{label:<22}{cells[0]:>22}{cells[1]:>22}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
