"""Trial fingerprints are byte-identical across refactors: values pinned from main at f9e398c.

A change here means every existing study folder would be refused on resume
("other settings") and its trials retrained: only ever change these on purpose.
"""

from __future__ import annotations

from drivefx_core.provenance import fingerprint
from drivefx_core.study import plan_study

PINNED = {
    # (extractors, overrides) -> {(extractor, seed): fingerprint}, study settings fingerprint.
    # Study settings fingerprints changed on purpose once (issue #24): extractor.norm left
    # them (BatchNorm arms' trial settings name it); resume compares old records without it.
    "paper defaults": (
        ["nature_cnn", "sam_msnet"], {},
        {("nature_cnn", 0): "5559829e3c7ecbe8", ("sam_msnet", 0): "856617e39dc0c3b9",
         ("nature_cnn", 1): "eb50713240a9c17d", ("sam_msnet", 1): "627c2d4d7ef0a23c"},
        "ccc655e6eb2822cf",
    ),
    # resnet18 under norm=freeze, drivefx's default until issue #24: the fingerprints it had
    "overrides, freeze": (
        ["resnet18"], {"extractor.features_dim": 128, "ppo.gamma": 0.95, "extractor.norm": "freeze"},
        {("resnet18", 0): "78ecaa6ac76dc412", ("resnet18", 1): "5f1a102178fd3b3a"},
        "3cab460f24672d8e",
    ),
    # ... and under today's default from scratch, norm=auto -> group: another network, so
    # other fingerprints (the arm's settings name its mode)
    "overrides": (
        ["resnet18"], {"extractor.features_dim": 128, "ppo.gamma": 0.95},
        {("resnet18", 0): "22c8b40d71cd874b", ("resnet18", 1): "21108a8032d592df"},
        "3cab460f24672d8e",
    ),
}


def test_fingerprints_are_unchanged(tmp_path):
    for name, (extractors, overrides, trials, settings) in PINNED.items():
        plan = plan_study(extractors, steps=1000, seeds=2, out=tmp_path / "study", overrides=overrides)
        got = {(s.extractor, s.seed): s.fingerprint for s in plan.specs}
        assert got == trials, name
        assert fingerprint(plan.settings) == settings, name


def test_a_study_recorded_with_norm_in_its_settings_still_compares_equal():
    """study.json files written before issue #24 hold extractor.norm='freeze' in their settings."""
    import json

    from drivefx_core.config import resolve_rollout
    from drivefx_core.study.settings import build_config, comparable_settings, study_settings
    from tests.conftest import REPO

    # results/paper-cpu's study.json as committed before issue #24 (the correction replaces it)
    old = json.loads((REPO / "tests" / "data" / "pre_issue24_study_settings.json").read_text())
    assert old["settings"]["extractor"]["norm"] == "freeze"
    cfg, _ = resolve_rollout(build_config(REPO / "configs" / "paper-cpu.toml"))
    assert fingerprint(comparable_settings(old["settings"])) == fingerprint(study_settings(cfg))
