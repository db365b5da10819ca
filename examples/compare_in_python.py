"""Compare feature extractors from Python (a notebook does the same).

    python examples/compare_in_python.py            # a tiny study, about a minute on 2 CPUs
    python examples/compare_in_python.py --paper    # the paper's four at 50k steps (hours)

Rerunning skips finished trials and resumes unfinished ones; changing a setting
for the same ``out`` folder is refused (pick a new folder).
"""

from __future__ import annotations

import sys

from drivefx_core.study import compare, summarize

TINY = {
    "env.config.duration": 10,  # 10 s episodes
    "env.config.observation.observation_shape": [64, 64],  # small frames: fast CNNs
    "extractor.features_dim": 64,
    "extractors.sam_msnet.widths": [8, 16, 16],
    "extractors.sam_msnet.hidden": [64],
    "ppo.n_steps": 128,
    "ppo.n_epochs": 4,
    "eval.episodes": 3,
    "eval.freq": 256,
    "eval.periodic_episodes": 2,
    "train.checkpoint_freq": 256,
}


def main() -> None:
    if "--paper" in sys.argv:
        summary = compare(
            None,  # the paper's four: sam_msnet, mobilenet_v3_small, squeezenet1_1, resnet18
            steps=50_000, seeds=2, scenario="paper", out="studies/paper-small-py",
            config="configs/paper.toml", overrides={"eval.episodes": 5}, progress=True,
        )
    else:
        summary = compare(
            ["nature_cnn", "sam_msnet"], steps=1024, seeds=2, scenario="paper",
            out="studies/example-python", overrides=TINY, progress=True,
            on_result=lambda r: print(f"{r.label} seed {r.seed}: {r.state}"),
        )

    print(summary.to_markdown())
    for row in summary.rows:
        print(f"{row.label:>28}: survival {row.survival_s_mean:.2f} s, return {row.return_mean:.2f}, "
              f"crash rate {row.crash_rate:.2f} over {row.seeds_done} seed(s)")
        for seed, ev in sorted(row.per_seed.items()):
            print(f"{'':>30}seed {seed}: return {ev['mean_return']:.2f}, survival {ev['mean_survival_s']:.2f} s")
    # the summary is also readable later from the folder alone
    assert summarize(summary.out).rows[0].return_mean == summary.rows[0].return_mean


if __name__ == "__main__":
    main()
