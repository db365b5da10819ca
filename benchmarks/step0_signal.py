"""Each trial's step-0 network, rebuilt from its trial folder, through the signal check.

A trial records the signal check's numbers on its own step-0 network in ``status.json``
(``signal``), but only trials started by drivefx code that did so, and (before the step-0
records were carried across attempts) only until the trial was resumed. This rebuilds the
step-0 network of every trial of a study exactly as its first attempt built it (its
``config.json``: extractor, options, seed and protocol; a fresh PPO at the trial's seed,
``norm=calibrate`` applied, in a throw-away folder with no checkpoint to resume from) and
measures it on the trial's own frames, as the trial does before training. Where the trial
recorded its numbers, the rebuilt ones must equal them: that is the check that the rebuild
is the trial's network. Run it with the code the study was trained with on its
``PYTHONPATH`` (a pinned worktree), so the network is built as it was::

    cd /work/pin9 && PYTHONPATH=/work/pin9 /work/main/.venv/bin/python \\
        /work/main/benchmarks/step0_signal.py /work/studies/paper-cpu-fix \\
        --out /work/main/benchmarks/results/step0_signal-paper-cpu

Writes ``<out>.json`` and ``<out>.md``: per trial, recorded or rebuilt, the numbers, and
whether it passes, and the step-0 network's hash (``state_sha256``). Run at the commit a
trial was first trained with where that differs (code from before trials measured themselves
gives the hash only): equal hashes at both commits mean the numbers measured at the later one
are that trial's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

KEYS = ("spread_acting", "spread_learning", "feature_scale", "min_gradient_ratio",
        "first_layer_gradient_ratio", "passed")
COLUMNS = (*KEYS, "state_sha256")


def _trial_api():
    """(the attempt class, TrialSpec, train_env_seed) of the drivefx code on the path: the trial
    package of today, or the single module of the correction study's pinned code (f2441b7)."""
    try:
        from drivefx_core.trial.attempt import _TrialRun, train_env_seed
        from drivefx_core.trial.spec import TrialSpec
    except ImportError:
        from drivefx_core.trial import TrialSpec, _TrialRun, train_env_seed
    return _TrialRun, TrialSpec, train_env_seed


def state_hash(policy) -> str:
    """SHA-256 (16 hex digits) over the policy's state dict, names and values: equal hashes,
    equal networks."""
    import hashlib

    h = hashlib.sha256()
    for name, value in sorted(policy.state_dict().items()):
        h.update(name.encode())
        h.update(value.detach().float().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _measure(cfg_rec: dict) -> dict:
    """The signal check's numbers on the step-0 network of the trial whose ``config.json`` is ``cfg_rec``."""
    import torch

    from drivefx_core.evaluation import env_options
    from drivefx_core.scenarios import make_vec_env

    run_class, TrialSpec, train_env_seed = _trial_api()  # noqa: N806  (a class)
    with tempfile.TemporaryDirectory(prefix="drivefx-step0-") as tmp:
        spec = TrialSpec(extractor=cfg_rec["extractor"], extractor_kwargs=cfg_rec["extractor_kwargs"],
                         seed=int(cfg_rec["seed"]), out=tmp, config=cfg_rec["config"])
        run = run_class(spec)
        torch.set_num_threads(int(run.cfg.train.torch_threads or 1))
        opts = env_options(run.cfg.env.stack_size, run.cfg.env.config)
        if hasattr(run.cfg.train, "vec_env"):  # older code has one kind of vectorised env
            opts["vec_env"] = run.cfg.train.vec_env
        vec_env = make_vec_env(run.scenario, run.cfg.train.n_envs, seed=train_env_seed(spec.seed), **opts)
        try:
            model, resumed_from, _ = run.build_or_load(vec_env)
            assert resumed_from is None, "a throw-away folder has no checkpoint"
            # code from before trials measured themselves: the network's hash only, which
            # says whether another commit builds the same step-0 network (then its numbers apply)
            built = state_hash(model.policy)  # before any measurement touches it
            out = run.measure_signal(model) if hasattr(run, "measure_signal") else {}
            return {**out, "state_sha256": built}
        finally:
            vec_env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="output path without suffix")
    ap.add_argument("--all", action="store_true",
                    help="rebuild every trial, also those that recorded their numbers (default: "
                         "those without, and one recorded trial per arm as the rebuild's check)")
    args = ap.parse_args()
    rec = json.loads((args.study / "study.json").read_text())
    rows, checked_arms = [], set()
    for t in rec["trials"]:
        folder = args.study / t["folder"]
        status = json.loads((folder / "status.json").read_text())
        recorded = status.get("signal") if isinstance(status.get("signal"), dict) else None
        arm = folder.parent.name
        if recorded and not args.all and arm in checked_arms:
            rows.append({"trial": t["folder"], "recorded": recorded, "rebuilt": None})
            continue
        cfg_rec = json.loads((folder / "config.json").read_text())
        rebuilt = _measure(cfg_rec)
        if recorded:
            checked_arms.add(arm)
        rows.append({"trial": t["folder"], "recorded": recorded, "rebuilt": rebuilt})
        print(t["folder"], "recorded" if recorded else "not recorded",
              {k: rebuilt.get(k) for k in COLUMNS}, file=sys.stderr, flush=True)
    mismatches = [r["trial"] for r in rows if r["recorded"] and r["rebuilt"]
                  and any(r["recorded"].get(k) != r["rebuilt"].get(k) for k in KEYS)]
    out = {"study": str(args.study), "keys": list(KEYS), "rows": rows, "rebuild_mismatches": mismatches,
           "every_trial_passes": all((r["rebuilt"] or r["recorded"]).get("passed") is True for r in rows)}
    # where the code could not measure (no per-trial signal then), passing is not known
    out["every_trial_passes"] = out["every_trial_passes"] if all(
        "passed" in (r["rebuilt"] or r["recorded"]) for r in rows) else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# Step-0 signal of every trial of `{args.study.name}`", "",
             "`python benchmarks/step0_signal.py` (its docstring says how it rebuilds a trial's step-0 "
             "network). \"recorded\": the trial's own `status.json`; \"rebuilt\": measured now; both: "
             "the rebuild's check (they must be equal).", "",
             "| trial | source | spread acting | spread learning | feature scale | min grad/weight "
             "| first layer grad/weight | passes | step-0 network sha256 |",
             "|---|---|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        src = ("recorded = rebuilt" if r["recorded"] and r["rebuilt"] and r["trial"] not in mismatches
               else "recorded != rebuilt" if r["trial"] in mismatches
               else "recorded" if r["recorded"] else "rebuilt")
        s = r["rebuilt"] or r["recorded"]
        lines.append(f"| `{r['trial']}` | {src} | " + " | ".join(f"{s.get(k, '-')}" for k in COLUMNS) + " |")
    verdict = {True: "yes", False: "no", None: "not measured"}[out["every_trial_passes"]]
    lines += ["", f"Every trial passes: **{verdict}**; rebuilds that differ from the trial's record: {', '.join(mismatches) or 'none'}."]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"{args.out}.md: every trial passes: {out['every_trial_passes']}; mismatches: {mismatches or 'none'}")


if __name__ == "__main__":
    main()
