"""Measuring: the engine of ``drivefx bench`` (:mod:`drivefx_core.measure.bench`).

It sits above everything it measures (extractors, scenario envs, PPO) and below
the CLI, which only parses and prints (:mod:`drivefx_core.cli.bench`).
"""
