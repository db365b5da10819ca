"""docs/results.md is generated from the committed study: its blocks, their update, and the check.

The tiny study is the session's shared trained one (tests/tiny_studies.py) with its
robustness matrix; the last test holds the committed page to the committed study.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.results_page import (
    _BLOCK,
    BLOCKS,
    PAIRED_BLOCKS,
    _ci,
    _separable,
    render_blocks,
    stale_blocks,
    update_page,
)
from drivefx_core.errors import ConfigError
from drivefx_core.report import build_report
from tests.tiny_studies import EXTRACTORS, REPS

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "results.md"
COMMITTED = REPO / "results" / "paper-cpu"
SCRIPT = REPO / "benchmarks" / "results_page.py"  # repository tooling, beside the benchmarks


@pytest.fixture(scope="module")
def reported(tiny_robust_study, tiny_robust_matrix):
    build_report(tiny_robust_study, media=False, reps=REPS, latency_reps=1)
    return tiny_robust_study


def test_every_block_is_computed_from_the_study_files(reported):
    blocks = render_blocks(reported)
    assert set(blocks) == set(BLOCKS)
    rep = json.loads((reported / "report" / "report.json").read_text())
    for arm in EXTRACTORS:  # each arm's IQM survival exactly as report.json has it; 2 seeds: no interval
        iqm = rep["metrics"]["survival_s"]["arms"][arm]["iqm"]
        assert iqm["ci95"] is not None  # rliable gives one from 2 seeds; the page, like summary.md, does not
        assert f"`{arm}` | 2 | {iqm['value']:,.2f} (too few seeds for a CI)" in blocks["ranking"]
    assert "untrained nature_cnn" in blocks["baselines"] and "lane keeper" in blocks["baselines"]
    # no sittings log: the commit is the one the trials recorded (none outside a checkout)
    from drivefx_core.provenance import source_commit

    commit = source_commit()
    if commit is None:
        assert "Code at commit" not in blocks["study"]
    else:
        short = commit[:7] + ("-dirty" if commit.endswith("-dirty") else "")
        assert f"- Code at commit {short}." in blocks["study"], blocks["study"]
    assert "`sam_msnet` vs `nature_cnn`" in blocks["improvement"]
    assert "`nature_cnn` vs `sam_msnet`" in blocks["power"]
    assert "sam_msnet` learns best from scratch, in survival" in blocks["verdict"]
    matrix = json.loads((reported / "robustness" / "matrix.json").read_text())
    for c in matrix["conditions"]:
        assert f"`{c['id']}`" in blocks["robustness"]
    assert "Mean drop over every perturbation at level 3" in blocks["robustness"]
    assert "Smallest mean drop" in blocks["robustness"]  # 2 seeds: named, not called separable
    # learning: one row per finished seed, each median read from that seed's own logs
    import csv
    import statistics

    for t in rep["trials"]:
        rows = list(csv.DictReader((reported / t["folder"] / "progress.csv").open()))
        kl = [float(r["train/approx_kl"]) for r in rows if r.get("train/approx_kl")]
        kl = statistics.median(kl[10:] or kl)  # a tiny trial has under 10 updates: all of them
        untrained = json.loads((reported / t["folder"] / "evaluation_untrained.json").read_text())
        line = next(ln for ln in blocks["learning"].splitlines() if ln.startswith(f"| `{t['label']}` | {t['seed']} |"))
        assert f"{untrained['mean_survival_s']:.2f} -> {t['mean_survival_s']:.2f}" in line, line
        assert f"| {kl:.2g} |" in line, (kl, line)
        # the updates after the first whose first layer got under the signal check's 1e-5 of its weights
        diag = list(csv.DictReader((reported / t["folder"] / "diagnostics.csv").open()))[1:]
        starved = sum(float(r["grad_ratio_first"]) < 1e-5 for r in diag)
        assert f"| {starved} of {len(diag)} |" in line, (starved, line)


def test_robustness_reading_separates_by_interval_and_flags_arms_that_learned_little():
    from benchmarks.results_page import _robustness_reading

    drops = {"a": {"value": 0.5, "ci95": [0.2, 0.9]}, "b": {"value": 1.0, "ci95": [0.8, 1.5]},
             "c": {"value": 3.0, "ci95": [2.0, 4.0]}}
    gain = {"a": {"ratio": 1.1}, "b": {"ratio": 2.6}, "c": {"ratio": 2.5}}
    text = _robustness_reading(["a", "b", "c"], drops, {"a": 5, "b": 5, "c": 5}, gain)
    assert "**Degrades least: `a`**, mean drop 0.50 [0.20, 0.90] s" in text
    assert "lies below that of `c`" in text and "overlaps that of `b`" in text
    assert "`a` survives under x1.5" in text and "`b`" not in text.split("\n")[1]
    # among the arms that learned, b (the smaller drop) against c
    assert "**Among the arms that learned (x1.5 or more), degrades least: `b`**, mean drop 1.00 [0.80, 1.50] s; " \
           "its interval lies below that of `c`." in text
    few = _robustness_reading(["a", "b"], drops, {"a": 2, "b": 5}, {})
    assert "too few arms or seeds" in few and "under x1.5" not in few
    one_short = _robustness_reading(["a", "b", "c"], drops, {"a": 5, "b": 2, "c": 5}, {})
    assert "`b` (2 seeds) not compared (under 3 seeds" in one_short and "lies below that of `c`" in one_short


def test_intervals_from_three_seeds_on():
    est = {"value": 11.4, "ci95": [10.56, 12.24]}
    assert _ci(est, n=3) == "11.40 [10.56, 12.24]"
    assert _ci(est, n=2) == _ci({"value": 11.4, "ci95": None}) == "11.40 (too few seeds for a CI)"
    assert _separable([0.6, 0.9], "a", "b", 3) == "yes: a better"
    assert _separable([0.6, 0.9], "a", "b", 2) == "too few seeds"
    assert _separable([0.1, 0.6], "a", "b", 5) == "not separable"


def test_update_then_check_and_a_hand_edit_is_caught(reported, tmp_path):
    page = tmp_path / "results.md"
    shutil.copy(PAGE, page)
    # the page's paired blocks (the erratum) name a study beside the page's: put one there
    study = tmp_path / "study"
    shutil.copytree(reported, study)
    for other in {m["other"] for m in _BLOCK.finditer(page.read_text()) if m["other"]}:
        shutil.copytree(reported, tmp_path / other)
    reported = study
    assert set(update_page(page, reported)) <= set(BLOCKS) | set(PAIRED_BLOCKS)
    assert stale_blocks(page, reported) == []
    assert update_page(page, reported) == []  # a second run changes nothing
    text = page.read_text()
    start = text.index("<!-- drivefx:begin ranking -->")
    edited = text[:start] + text[start:].replace("| 1 |", "| 7 |", 1)
    page.write_text(edited)
    assert stale_blocks(page, reported) == ["ranking"]
    cmd = [sys.executable, str(SCRIPT), str(reported), str(page), "--check"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 1 and "ranking" in proc.stderr and "Traceback" not in proc.stderr
    assert subprocess.run(cmd[:-1], capture_output=True, text=True).returncode == 0
    assert subprocess.run(cmd, capture_output=True, text=True).returncode == 0


def test_a_folder_without_a_report_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path),
                           str(PAGE), "--check"], capture_output=True, text=True)
    assert proc.returncode == 2 and "drivefx report" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_committed_page_equals_the_committed_study():
    assert (COMMITTED / "study.json").is_file(), "results/paper-cpu is the committed results study"
    assert stale_blocks(PAGE, COMMITTED) == [], (
        "docs/results.md is out of date: python benchmarks/results_page.py results/paper-cpu docs/results.md")


def _corrected_pair(reported, tmp_path):
    """The tiny study as an 'after', and beside it a copy as the 'before' it corrects, with one seed's
    score and one P(improvement) interval changed (what a correction changes)."""
    after = tmp_path / "after"
    shutil.copytree(reported, after)
    before = tmp_path / "before"
    shutil.copytree(reported, before)
    rep_path = before / "report" / "report.json"
    rep = json.loads(rep_path.read_text())
    rep["metrics"]["survival_s"]["arms"]["nature_cnn"]["per_seed"]["0"] = 1.25
    # in return, the before study separates the pair (as if it had 3 seeds an arm); 2 seeds do not
    for arm in EXTRACTORS:
        rep["metrics"]["return"]["arms"][arm]["n_seeds"] = 3
    for p in rep["metrics"]["return"]["probability_of_improvement"]:
        if p["x"] == "sam_msnet" and p["y"] == "nature_cnn":
            p["ci95"] = [0.9, 1.0]
    rep_path.write_text(json.dumps(rep))
    return before, after


def test_the_erratum_block_sets_each_row_and_reading_before_beside_after(reported, tmp_path):
    before, after = _corrected_pair(reported, tmp_path)
    text = render_blocks(after, before=before)["erratum"]
    rep = json.loads((reported / "report" / "report.json").read_text())
    for arm in EXTRACTORS:  # unchanged rows: one number, not "a -> a"
        iqm = rep["metrics"]["survival_s"]["arms"][arm]["iqm"]["value"]
        assert f"| `{arm}` | 2 | {iqm:,.2f} (too few seeds for a CI) |" in text, text
    after_seed0 = rep["metrics"]["survival_s"]["arms"]["nature_cnn"]["per_seed"]["0"]
    assert f"| `nature_cnn` | 1.25 -> {after_seed0:.2f} |" in text
    assert "`before`, 4 of 4 trials finished" in text and "After: `after`" in text
    survival = next(ln for ln in text.splitlines() if ln.startswith("| survival (s) | `sam_msnet` vs `nature_cnn`"))
    assert survival.endswith("too few seeds | no |"), survival  # 2 seeds either side: no reading
    ret = next(ln for ln in text.splitlines() if ln.startswith("| return | `sam_msnet` vs `nature_cnn`"))
    assert ": yes: sam_msnet better |" in ret and ret.endswith("too few seeds | **yes** |"), ret
    assert "learns best from scratch), in survival (s): too few finished seeds to tell, unchanged." in text
    assert "in return: **supported before, too few finished seeds to tell after.**" in text


def test_a_page_names_the_study_its_erratum_compares_with(reported, tmp_path):
    before, after = _corrected_pair(reported, tmp_path)
    page = tmp_path / "results.md"
    page.write_text("Prose.\n<!-- drivefx:begin erratum before -->\nold\n<!-- drivefx:end erratum -->\n"
                    "<!-- drivefx:begin ranking -->\n<!-- drivefx:end ranking -->\n")
    assert sorted(stale_blocks(page, after)) == ["erratum", "ranking"]
    assert sorted(update_page(page, after)) == ["erratum", "ranking"]
    assert stale_blocks(page, after) == []
    text = page.read_text()
    assert "<!-- drivefx:begin erratum before -->\nBefore: `before`" in text and "old" not in text
    page.write_text(text.replace("drivefx:begin erratum before", "drivefx:begin erratum gone"))
    with pytest.raises(ConfigError, match="'erratum' compares with .*gone.*not a study folder"):
        stale_blocks(page, after)
    page.write_text(text.replace("drivefx:begin erratum before", "drivefx:begin erratum"))
    with pytest.raises(ConfigError, match="names no second one"):
        stale_blocks(page, after)
