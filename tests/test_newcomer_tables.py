"""Tables that survive a pipe and an 80-column terminal (issue #27: L01, S01, H01-H03, K01b)."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _drivefx(*args: str, tty_columns: int | None = None) -> str:
    env = {**os.environ, "DRIVEFX_NO_PROGRESS": "1"}
    env.pop("COLUMNS", None)
    if tty_columns:  # rich treats the output as a terminal of that width
        env.update(TTY_COMPATIBLE="1", COLUMNS=str(tty_columns))
    exe = Path(sys.executable).with_name("drivefx")
    out = subprocess.run([str(exe), *args], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=True).stdout
    return ANSI.sub("", out)


def _words_whole(text: str, records: list[dict], keys: tuple[str, ...]) -> None:
    """Every word of these fields appears whole in the printed text (none broken across lines)."""
    printed = set(re.findall(r"\S+", text.replace("│", " ").replace("┃", " ")))
    for rec in records:
        for key in keys:
            for word in str(rec[key]).split():
                assert word in printed, (word, rec[key])


def test_list_extractors_in_a_pipe_is_one_line_per_extractor():
    records = json.loads(_drivefx("list-extractors", "--json"))
    out = _drivefx("list-extractors")
    lines = out.splitlines()
    assert "┃" not in out and "│" not in out  # plain, no box
    for rec in records:
        line = next(x for x in lines if x.split()[:1] == [rec["name"]])
        assert rec["summary"] in line and rec["family"] in line  # the whole row on one line
    assert len(lines) == len(records) + 3  # title, header, rows, the --json footnote
    assert "--json" in lines[-1]


def test_scenarios_in_a_pipe_is_one_line_per_scenario():
    records = json.loads(_drivefx("scenarios", "--json"))
    lines = _drivefx("scenarios").splitlines()
    for rec in records:
        line = next(x for x in lines if x.split()[:1] == [rec["name"]])
        assert rec["env_id"] in line and rec["summary"] in line
    assert len(lines) == len(records) + 3


def test_list_extractors_and_scenarios_at_80_columns_break_no_word():
    for args, keys in ((("list-extractors",), ("name", "summary")), (("scenarios",), ("name", "summary"))):
        records = json.loads(_drivefx(*args, "--json"))
        out = _drivefx(*args, tty_columns=80)
        assert max(len(x) for x in out.splitlines()) <= 80
        _words_whole(out, records, keys)
        assert "Not shown at 80 columns" in out  # the dropped columns are named, not cut off


def _one_seed_summary():
    from drivefx_core.study.summary import Summary, SummaryRow

    def row(label, ret, surv, kind="arm", vs=None):
        return SummaryRow(label=label, extractor=label.split()[-1], pretrained=False, seeds_done=1,
                          seeds_total=1, return_mean=ret, return_ci=None, survival_s_mean=surv,
                          survival_s_ci=None, crash_rate=0.25, off_road_rate=0.5, train_time_s_mean=21.04,
                          kind=kind, vs_untrained=vs)

    vs = {"ratio": 1.53, "difference": 2.1, "ci95": None}
    rows = [row("mobilenet_v3_small", 12.3349, 5.41, vs=vs), row("sam_msnet", 39.125, 11.8, vs=vs)]
    baselines = [row("untrained mobilenet_v3_small", 22.875, 4.2, "baseline"),
                 row("untrained sam_msnet", 3.5, 1.0, "baseline"), row("lane keeper", 61.0, 21.7, "baseline")]
    return Summary(out="x", scenario="paper", steps=256, episodes=3, rows=rows, missing=[],
                   baselines=baselines)


def test_summary_of_a_one_seed_study_at_80_columns():
    """H03: at 80 columns the return values themselves were cut ("12.…")."""
    from rich.console import Console

    from drivefx_core.cli.tables import Column, print_table

    summary = _one_seed_summary()
    title, rows, notes = summary.display()
    con = Console(force_terminal=True, width=80, record=True, color_system=None)
    print_table([Column(*c) for c in summary.DISPLAY_COLUMNS], rows, title=title, footnotes=notes, console=con)
    out = con.export_text()
    assert max(len(x) for x in out.splitlines()) <= 80
    for r in [*summary.rows, *summary.baselines]:
        line = next(x for x in out.splitlines() if f" {r.label} " in x)  # the label whole, on one line
        assert f"{r.return_mean:.2f}" in line and f"{r.survival_s_mean:.1f}" in line
    assert "…" not in out
    assert out.count("too few seeds") == 1  # once, as a footnote
    assert not math.isnan(summary.rows[0].return_mean)
