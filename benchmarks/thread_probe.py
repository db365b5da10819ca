"""Does a trained policy drive the same races at another torch thread count?

For each trial folder given: reload its ``model.zip``, race it again on its evaluation races
at 1 and at 2 threads (how many races equal ``evaluation.json``'s), and find the first module
whose output differs between the two counts on the first race's first observation
(docs/reproducing-the-paper.md, "Same machine, another thread count")::

    python benchmarks/thread_probe.py /work/studies/paper-cpu-fix/{mobilenet_v3_small,sam_msnet}/seed_0

Run it with the code the trials were trained with on ``PYTHONPATH`` for an old study.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

COUNTS = (1, 2)


def first_difference(policy, obs) -> str:
    """The first module (in execution order) whose output differs between the thread counts."""
    import torch

    x, _ = policy.obs_to_tensor(obs)

    def outputs(n: int) -> list[tuple[str, str, object]]:
        torch.set_num_threads(n)
        seen: list[tuple[str, str, object]] = []
        hooks = [m.register_forward_hook(lambda mod, _i, o, name=name: seen.append(
            (name, type(mod).__name__, o.detach().clone() if torch.is_tensor(o) else None)))
            for name, m in policy.features_extractor.named_modules() if name]
        try:
            with torch.no_grad():
                policy.extract_features(x, policy.features_extractor)
        finally:
            for h in hooks:
                h.remove()
        return seen

    runs = [outputs(n) for n in COUNTS]
    for (name, kind, a), (_, _, b) in zip(*runs, strict=True):
        if torch.is_tensor(a) and torch.is_tensor(b) and a.shape == b.shape and not torch.equal(a, b):
            return (f"{name} ({kind}, {tuple(a.shape)}, {str(a.dtype).replace('torch.', '')}): "
                    f"max difference {(a.float() - b.float()).abs().max().item():.2g}")
    return f"none of {len(runs[0])} module outputs"


def probe(folder: Path) -> dict:
    import torch

    from drivefx_core.config import Config
    from drivefx_core.evaluation import env_options, evaluate
    from drivefx_core.report.animation import load_model
    from drivefx_core.scenarios import make_env

    cfg = Config.from_dict(json.loads((folder / "config.json").read_text())["config"])
    recorded = json.loads((folder / "evaluation.json").read_text())
    opts = env_options(cfg.env.stack_size, cfg.env.config)
    model = load_model(folder / "model.zip")
    before = torch.get_num_threads()
    row: dict = {"trial": str(folder), "recorded_survival_s": recorded["mean_survival_s"]}
    try:
        for n in COUNTS:
            torch.set_num_threads(n)
            ev = evaluate(model, cfg.env.scenario, seeds=recorded["seeds"], env_options=opts)
            equal = sum(a.steps == b["steps"] and a.episode_return == b["episode_return"]
                        for a, b in zip(ev.episodes, recorded["per_episode"], strict=True))
            row[f"threads_{n}"] = {"survival_s": round(ev.mean_survival_s, 4), "races_equal": equal,
                                   "races": len(ev.episodes)}
        env = make_env(cfg.env.scenario, **opts)
        try:
            obs, _ = env.reset(seed=int(recorded["seeds"][0]))
        finally:
            env.close()
        row["first_difference"] = first_difference(model.policy, obs)
    finally:
        torch.set_num_threads(before)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trials", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="write <out>.json")
    args = ap.parse_args()
    rows = []
    for folder in args.trials:
        row = probe(folder)
        rows.append(row)
        cells = ", ".join(f"{n} thread(s): {row[f'threads_{n}']['survival_s']} s, "
                          f"{row[f'threads_{n}']['races_equal']} of {row[f'threads_{n}']['races']} races equal"
                          for n in COUNTS)
        print(f"{folder}: recorded {row['recorded_survival_s']} s; {cells}; first difference: "
              f"{row['first_difference']}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
