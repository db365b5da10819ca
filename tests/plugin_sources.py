"""Source of small third-party plugins for the contract tests (written to disk by make_plugin_dist)."""

# two extractors that pass the contract
GOOD_PAIR = """
from torch import nn
from drivefx_core import ExtractorSpec, hookimpl

def small(ctx):
    return nn.Sequential(nn.Conv2d(ctx.in_channels, 4, 8, stride=8), nn.ReLU())

def wide(ctx):
    return nn.Sequential(nn.Conv2d(ctx.in_channels, 8, 10, stride=10), nn.ReLU())

@hookimpl
def register_extractors(register):
    register(ExtractorSpec(name="tp_small", family="t", summary="s", factory=small))
    register(ExtractorSpec(name="tp_wide", family="t", summary="s", factory=wide))
"""

# one extractor the kit rejects (a parameter no gradient reaches), one whose factory raises
BAD_PAIR = """
from torch import nn
from drivefx_core import ExtractorSpec, hookimpl

class HalfUsed(nn.Module):
    def __init__(self, ctx):
        super().__init__()
        self.used = nn.Conv2d(ctx.in_channels, 4, 8, 8)
        self.unused = nn.Linear(3, 3)  # forward never reaches it

    def forward(self, x):
        return self.used(x)

def explodes(ctx):
    raise RuntimeError("factory boom")

@hookimpl
def register_extractors(register):
    register(ExtractorSpec(name="tp_halfused", family="t", summary="s", factory=HalfUsed))
    register(ExtractorSpec(name="tp_explodes", family="t", summary="s", factory=explodes))
"""

FAILS_TO_IMPORT = "raise ImportError('needs libfoo')\n"
