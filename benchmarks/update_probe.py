"""A stand-in for PPO's first update, outside PPO (docs/extractors.md, "Frozen statistics kill ResNet-18").

Each ``NAME:NORM:STEPS:BATCH`` builds the extractor as PPO builds it
(:func:`drivefx_core.signalcheck.build_as_ppo`, then ``calibrate``'s statistics),
takes STEPS steps of the policy's own Adam (lr 3e-4) with PPO's gradient clipping
(0.5) on random minibatches of BATCH of 64 ``paper`` frames (64x64, 2.0 px/m),
regressing the policy mean and the value on random targets, and prints the mean
|feature| before and after and the smallest gradient/weight of any layer afterwards.

    python benchmarks/update_probe.py resnet18:calibrate:32:64 resnet18:freeze:32:64 resnet18:group:32:64
"""

from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")


def main() -> None:
    import gymnasium as gym
    import numpy as np
    import torch

    from drivefx_core.extractor import calibrate_norm
    from drivefx_core.signalcheck import build_as_ppo, gradient_ratios, scenario_frames

    torch.set_num_threads(1)
    env = {"config": {"observation": {"observation_shape": [64, 64], "scaling": 2.0}, "duration": 30}}
    frames = scenario_frames("paper", env, 64, 0)
    calib = scenario_frames("paper", env, 64, 1)
    x = torch.as_tensor(np.array(frames)).float() / 255

    def heads_loss(policy, batch, gen):
        policy.zero_grad(set_to_none=True)
        mean = policy.get_distribution(batch).distribution.mean
        value = policy.predict_values(batch)
        loss = ((mean - torch.randn(mean.shape, generator=gen)) ** 2).mean() \
            + 0.5 * ((value - torch.randn(value.shape, generator=gen)) ** 2).mean()
        loss.backward()

    for arg in sys.argv[1:]:
        name, norm, steps, bs = arg.split(":")
        torch.manual_seed(0)
        policy = build_as_ppo(name, gym.spaces.Box(0, 255, tuple(frames.shape[1:]), np.uint8), {"norm": norm})
        calibrate_norm(policy, calib)
        ext = policy.features_extractor
        policy.set_training_mode(False)
        with torch.no_grad():
            before = ext(x).abs().mean().item()
        gen = torch.Generator().manual_seed(1)
        policy.set_training_mode(True)
        t0 = time.perf_counter()
        for _ in range(int(steps)):
            heads_loss(policy, x[torch.randint(0, len(x), (int(bs),), generator=gen)], gen)
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            policy.optimizer.step()
        seconds = time.perf_counter() - t0
        policy.set_training_mode(False)
        with torch.no_grad():
            after = ext(x).abs().mean().item()
        policy.set_training_mode(True)
        heads_loss(policy, x, gen)
        ratios = gradient_ratios(ext)
        print(f"{name} {norm} {steps} steps of {bs}: mean |feature| {before:.3g} -> {after:.3g} "
              f"(x{after / before:.3g}); smallest grad/weight after {min(ratios.values()):.2g}, "
              f"first layer {next(iter(ratios.values())):.2g}; {seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main()
