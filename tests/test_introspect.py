"""Cost numbers against hand-computed values: parameters and FLOPs of ``nature_cnn``.

The formula for a conv layer: ``out_h * out_w * out_c * (in_c * k_h * k_w)``
multiply-adds, and for a linear layer ``in * out``. torch's flop counter (behind
``flops_per_observation``, so ``drivefx describe``, ``bench`` and the report)
counts a multiply-add as 2 FLOPs; bias adds and ReLUs are not counted.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from drivefx_core.extractor import build_extractor
from drivefx_core.introspect import count_parameters, flops_per_observation
from drivefx_core.numbers import human
from tests.conftest import run_cli

#: nature_cnn (Mnih et al. 2015): (out_channels, kernel, stride) per conv, then Linear + ReLU
NATURE_CONVS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))


def nature_cnn_by_hand(channels: int, size: int, features_dim: int) -> tuple[int, int]:
    """``(parameters, FLOPs)`` of nature_cnn + projection on a (channels, size, size) frame."""
    macs = params = 0
    c, s = channels, size
    for out_c, k, stride in NATURE_CONVS:
        s = (s - k) // stride + 1  # no padding
        macs += s * s * out_c * (c * k * k)
        params += out_c * c * k * k + out_c
        c = out_c
    flat = c * s * s
    macs += flat * features_dim
    params += flat * features_dim + features_dim
    return params, 2 * macs


def test_hand_formula_matches_known_numbers():
    # the paper-size frame (1, 150, 150): 36x36, 17x17 then 15x15 maps, 14400 features
    params, flops = nature_cnn_by_hand(1, 150, 256)
    assert flops == 2 * (36 * 36 * 32 * 64 + 17 * 17 * 64 * 512 + 15 * 15 * 64 * 576 + 14400 * 256)
    assert params == (32 * 64 + 32) + (64 * 512 + 64) + (64 * 576 + 64) + (14400 * 256 + 256)


@pytest.mark.parametrize(("shape", "features_dim"), [((1, 64, 64), 256), ((1, 150, 150), 256),
                                                     ((4, 84, 84), 32)])
def test_nature_cnn_flops_and_params_equal_the_formula(shape, features_dim):
    space = gym.spaces.Box(0, 255, shape, np.uint8)
    ext = build_extractor("nature_cnn", space, features_dim=features_dim)
    params, flops = nature_cnn_by_hand(shape[0], shape[1], features_dim)
    assert flops_per_observation(ext, shape) == flops
    assert count_parameters(ext) == (params, params)


def test_describe_reports_the_hand_computed_cost():
    params, flops = nature_cnn_by_hand(1, 150, 256)
    proc = run_cli("describe", "nature_cnn")
    assert proc.returncode == 0, proc.stderr
    assert f"params: {params:,} ({params:,} trainable); FLOPs per observation: {human(flops)}" in proc.stdout
