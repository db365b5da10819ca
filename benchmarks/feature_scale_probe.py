"""Does the size of the features set how far one PPO update moves the policy? (issue #24)

A causal test of the mechanism docs/results.md proposes for ``squeezenet1_1``'s flat
seeds: Adam sizes each step of the heads' first-layer weights, not of their output,
so features ``c`` times smaller move the policy ``c`` times less per update.

From one checkpoint of a trial, one rollout is collected once (the trial's own env,
settings and policy). Then, for each scale ``c``, the same policy is re-parametrised
so that it is *the same function*: the extractor's output is multiplied by ``c`` and
the first layer of the policy and value MLPs divided by ``c`` (their Adam moments
rescaled to match: first moment x ``c``, second x ``c^2``, so the optimiser's history
is the same history in the new units). One PPO update (the trial's ``n_epochs`` and
minibatches, same shuffling seed) runs on that same rollout from the same weights, and its approx KL and
clip fraction are printed. If only the features' size matters, KL grows with ``c``;
if the mechanism is wrong, it stays put. Before any update it also prints how
consistent the policy gradient is across the rollout's minibatches, how large it is,
and how much the policy's action mean varies over the rollout's states
(:func:`policy_gradient_consistency`).

    python benchmarks/feature_scale_probe.py /work/studies/paper-cpu-fix/squeezenet1_1/seed_1 \\
        --checkpoint 71680 --scales 1,3,10,30 --out benchmarks/results/feature_scale_probe
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")


def _rescale(model, c: float):
    """Make ``model``'s policy compute the same function with its features ``c`` times larger.

    Returns the hook's handle (remove it to undo the features' factor)."""
    import torch

    policy = model.policy
    if not policy.share_features_extractor:
        raise SystemExit("feature_scale_probe: the policy has separate extractors; this probe scales one.")
    handle = policy.features_extractor.register_forward_hook(lambda _m, _i, out: out * c)
    opt = policy.optimizer
    firsts = [net[0] for net in (policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net)]
    with torch.no_grad():
        for layer in firsts:
            layer.weight.div_(c)
            state = opt.state.get(layer.weight, {})
            if "exp_avg" in state:
                state["exp_avg"].mul_(c)
                state["exp_avg_sq"].mul_(c * c)
    return handle


def one_update(model, c: float, seed: int, vf_coef: float | None = None) -> dict[str, float]:
    """KL, clip fraction and losses of one PPO update of ``model`` at feature scale ``c`` (on its
    rollout buffer); the policy and its optimiser are put back as they were afterwards."""
    import numpy as np
    import torch
    from stable_baselines3.common.logger import configure

    policy = model.policy
    weights, opt = copy.deepcopy(policy.state_dict()), copy.deepcopy(policy.optimizer.state_dict())
    handle = _rescale(model, c)
    own_vf_coef = model.vf_coef
    model.vf_coef = own_vf_coef if vf_coef is None else vf_coef
    model.set_logger(configure(None, []))
    torch.manual_seed(seed)
    np.random.seed(seed)  # the rollout buffer's minibatch permutation
    try:
        model.train()
        got = dict(model.logger.name_to_value)
    finally:
        handle.remove()
        model.vf_coef = own_vf_coef
        policy.load_state_dict(weights)
        policy.optimizer.load_state_dict(opt)
    return {k.split("/", 1)[1]: float(v) for k, v in got.items() if k.startswith("train/")}


def policy_gradient_consistency(model) -> dict[str, float]:
    """How consistent the policy loss's gradient is across the rollout's minibatches, at the
    checkpoint's weights (no step taken), and where the policy's action means sit.

    ``consistency``: ||mean over minibatches of g|| / mean ||g|| over the whole network (1:
    every minibatch pushes the same way; 1/sqrt(minibatches): no common direction), also for
    the backbone and for the policy head alone. ``grad_norm``: mean ||g||.
    """
    import torch

    policy = model.policy
    parts = {
        "all": [p for p in policy.parameters() if p.requires_grad],
        "backbone": [p for p in policy.features_extractor.parameters() if p.requires_grad],
        "policy head": [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()],
    }
    grads: dict[str, list[torch.Tensor]] = {k: [] for k in parts}
    means = []
    for batch in model.rollout_buffer.get(model.batch_size):
        adv = batch.advantages
        if model.normalize_advantage and len(adv) > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        policy.zero_grad(set_to_none=True)
        _, log_prob, _ = policy.evaluate_actions(batch.observations, batch.actions.float())
        (-(adv * log_prob).mean()).backward()  # PPO's policy loss at ratio 1
        for k, ps in parts.items():
            grads[k].append(torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten().float()
                                       for p in ps]))
        with torch.no_grad():
            means.append(policy.get_distribution(batch.observations).distribution.mean.flatten().float())
    policy.zero_grad(set_to_none=True)
    out: dict[str, float] = {}
    for k, gs in grads.items():
        g = torch.stack(gs)
        norms = g.norm(dim=1)
        out[f"consistency {k}"] = float(g.mean(0).norm() / norms.mean())
        out[f"grad_norm {k}"] = float(norms.mean())
    mu = torch.cat(means)
    out["minibatches"] = float(len(grads["all"]))
    out["action mean |mu|"] = float(mu.abs().mean())
    out["action mean std over states"] = float(mu.std())
    out["action |mu| > 1"] = float((mu.abs() > 1).float().mean())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trial", help="a trial folder with checkpoints/")
    ap.add_argument("--checkpoint", type=int, required=True, help="checkpoint step, e.g. 71680")
    ap.add_argument("--scales", default="1,3,10,30")
    ap.add_argument("--vf-coefs", default="", help="also try these value-loss weights (default: the trial's "
                    "own only), e.g. 0.5,0.05,0: does the value loss crowd the policy out of the shared network?")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rollout and of the minibatch order")
    ap.add_argument("--out", help="write OUT.json and OUT.md")
    args = ap.parse_args(argv)

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from drivefx_core.evaluation import env_options
    from drivefx_core.scenarios.vec import make_vec_env
    from drivefx_core.trialfolder import TrialFolder

    torch.set_num_threads(1)
    folder = Path(args.trial)
    tf = TrialFolder(folder)
    meta = tf.read_config()
    env_cfg = meta["settings"]["config"]["env"]
    ckpt = folder / "checkpoints" / f"step_{args.checkpoint:09d}.zip"
    if not ckpt.is_file():
        raise SystemExit(f"feature_scale_probe: {ckpt} is not there; pick one of "
                         f"{sorted(p.stem for p in (folder / 'checkpoints').glob('*.zip'))}.")
    vec = make_vec_env(env_cfg["scenario"], 1, seed=10_000 + args.seed, vec_env="dummy",
                       **env_options(env_cfg.get("stack_size", 1), env_cfg.get("config")))
    model = PPO.load(ckpt, env=vec, device="cpu")
    model.set_random_seed(args.seed)
    model.set_logger(configure(None, []))
    t0 = time.time()
    _, callback = model._setup_learn(model.n_steps, callback=None, reset_num_timesteps=False)
    callback.on_training_start(locals(), globals())
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
    with torch.no_grad():
        buf = model.rollout_buffer.observations  # (steps, envs, *obs_shape)
        obs = torch.as_tensor(buf.reshape(-1, *buf.shape[2:])[:256]).float()
        scale0 = float(model.policy.extract_features(obs, model.policy.features_extractor).abs().mean())
    consistency = policy_gradient_consistency(model)
    print("  ".join(f"{k} {v:.3g}" for k, v in consistency.items()), flush=True)
    rows = []
    vf_coefs = [None] + [float(v) for v in args.vf_coefs.split(",") if v]
    for vf in vf_coefs:
        for c in [float(s) for s in args.scales.split(",")]:
            r = one_update(model, c, args.seed, vf)
            vf_used = model.vf_coef if vf is None else vf
            rows.append({"scale": c, "vf_coef": vf_used, "feature_scale": scale0 * c, **r})
            print(f"x{c:g}, vf_coef {vf_used:g}: mean |feature| {scale0 * c:.3g}  approx KL {r['approx_kl']:.4g}  "
                  f"clip fraction {r['clip_fraction']:.3g}  value loss {r['value_loss']:.3g}", flush=True)
    result = {"trial": str(folder), "checkpoint": args.checkpoint, "seed": args.seed, "n_steps": model.n_steps,
              "n_epochs": model.n_epochs, "gradient": consistency, "rows": rows, "seconds": round(time.time() - t0, 1)}
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        lines = [f"# Feature scale vs one PPO update: {folder} at {args.checkpoint} steps", "",
                 f"`python benchmarks/feature_scale_probe.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
                 "", "Same rollout, same function, only the features' size changed (module docstring).", "",
                 "| features x | vf_coef | mean abs feature | approx KL | clip fraction | value loss |",
                 "|---|---|---|---|---|---|"]
        lines += [f"| {r['scale']:g} | {r['vf_coef']:g} | {r['feature_scale']:.3g} | {r['approx_kl']:.4g} | {r['clip_fraction']:.3g} | "
                  f"{r['value_loss']:.3g} |" for r in rows]
        lines += ["", "At the checkpoint's weights, before any step (`policy_gradient_consistency`):", "",
                  *(f"- {k}: {v:.3g}" for k, v in consistency.items())]
        out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
