"""Trial fingerprints are byte-identical across refactors: values pinned from main at f9e398c.

A change here means every existing study folder would be refused on resume
("other settings") and its trials retrained: only ever change these on purpose.
"""

from __future__ import annotations

from drivefx_core.provenance import fingerprint
from drivefx_core.study import plan_study

PINNED = {
    # (extractors, overrides) -> {(extractor, seed): fingerprint}, study settings fingerprint
    "paper defaults": (
        ["nature_cnn", "sam_msnet"], {},
        {("nature_cnn", 0): "5559829e3c7ecbe8", ("sam_msnet", 0): "856617e39dc0c3b9",
         ("nature_cnn", 1): "eb50713240a9c17d", ("sam_msnet", 1): "627c2d4d7ef0a23c"},
        "9d7a2d9e9be72f5c",
    ),
    "overrides": (
        ["resnet18"], {"extractor.features_dim": 128, "ppo.gamma": 0.95},
        {("resnet18", 0): "78ecaa6ac76dc412", ("resnet18", 1): "5f1a102178fd3b3a"},
        "06a2bec2552adf7d",
    ),
}


def test_fingerprints_are_unchanged(tmp_path):
    for name, (extractors, overrides, trials, settings) in PINNED.items():
        plan = plan_study(extractors, steps=1000, seeds=2, out=tmp_path / "study", overrides=overrides)
        got = {(s.extractor, s.seed): s.fingerprint for s in plan.specs}
        assert got == trials, name
        assert fingerprint(plan.settings) == settings, name
