"""Vehicles vanish from the image below 1.5 px/m in highway-env: drivefx warns, and the
default and protocol scalings draw them (a study once ran with a blind agent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivefx_core.scenarios import make_env
from drivefx_core.scenarios.envs import VEHICLES_VISIBLE_SCALING, VehiclesInvisibleWarning

EGO_GREY = 200  # yellow ego with drivefx's paper weights (docs/scenarios.md)


def _ego_pixels(scaling: float) -> int:
    env = make_env("paper", config={"observation": {"observation_shape": [64, 64], "scaling": scaling}})
    try:
        obs, _ = env.reset(seed=1_000_000)
        return int((obs[-1] == EGO_GREY).sum())
    finally:
        env.close()


def test_below_the_threshold_no_vehicle_is_drawn_and_drivefx_warns():
    with pytest.warns(VehiclesInvisibleWarning, match="draws no vehicle"):
        assert _ego_pixels(VEHICLES_VISIBLE_SCALING - 0.05) == 0


def test_from_the_threshold_on_the_ego_is_drawn(recwarn):
    assert _ego_pixels(VEHICLES_VISIBLE_SCALING) > 0
    assert _ego_pixels(2.0) > _ego_pixels(VEHICLES_VISIBLE_SCALING)
    assert not [w for w in recwarn if issubclass(w.category, VehiclesInvisibleWarning)]


def test_the_cpu_protocol_sees_vehicles():
    from drivefx_core.config import load_config

    cfg = load_config(Path(__file__).parents[1] / "configs" / "paper-cpu.toml")
    scaling = cfg.env.config["observation"]["scaling"]
    assert np.isfinite(scaling) and scaling >= VEHICLES_VISIBLE_SCALING
