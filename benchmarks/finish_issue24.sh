#!/usr/bin/env bash
# Issue #24's last mechanical step, once the correction study (benchmarks/run_study_fix.sh,
# run by benchmarks/resume_issue24.sh) has finished its trials, robustness matrix and report:
# commit it as results/paper-cpu, keep the study it corrects beside it (results/paper-cpu-freeze),
# and regenerate what is computed from them. The erratum's prose in docs/results.md (what its
# generated block's new rows and readings mean) is written by hand afterwards.
#   bash benchmarks/finish_issue24.sh            # from the checkout's root
# Refuses, changing nothing, while any trial, the matrix or the report is missing.
set -euo pipefail
STUDIES=${STUDIES:-/work/studies}
STUDY=${STUDY:-$STUDIES/paper-cpu-fix}
REUSED=${REUSED:-$STUDIES/bn-group-mobilenet_v3_small}   # where its mobilenet seeds 0-2 ran
PY=${PY:-.venv/bin/python}
DRIVEFX=${DRIVEFX:-.venv/bin/drivefx}
missing=$("$PY" - "$STUDY" <<'EOF'
import json, sys
from pathlib import Path
study = Path(sys.argv[1])
out = []
rec = json.loads((study / "study.json").read_text())
for t in rec.get("trials", []):
    if not (study / t["folder"] / "evaluation.json").is_file():
        out.append(t["folder"])
for need in ("robustness/matrix.json", "report/report.json"):
    if not (study / need).is_file():
        out.append(need)
print(" ".join(out))
EOF
)
if [ -n "$missing" ]; then
  echo "finish_issue24: $STUDY is not finished ($missing); rerun benchmarks/resume_issue24.sh first." >&2
  exit 2
fi
# the study as committed before the correction stays committed, beside the corrected one, as
# results/paper-cpu-freeze: the erratum block of docs/results.md (<!-- drivefx:begin erratum
# paper-cpu-freeze -->) and the ablation's freeze rows are computed from it
OLD=${OLD:-results/paper-cpu-freeze}
if [ ! -f "$OLD/study.json" ]; then
  git mv results/paper-cpu "$OLD"
fi
rm -rf results/paper-cpu
"$DRIVEFX" export "$STUDY" results/paper-cpu
# one wall-time log: the reused mobilenet seeds' sittings, then the correction's own
{ cat "$REUSED.sittings.csv"; tail -n +2 "$STUDY.sittings.csv"; } > results/paper-cpu/sittings.csv
# the erratum's generated block (old and new rows, seeds and readings), placed once before the
# erratum's "What changes." paragraph; the hand-written table of the old rows above it can go then
"$PY" - docs/results.md "$(basename "$OLD")" <<'EOF'
import sys
from pathlib import Path
page, other = Path(sys.argv[1]), sys.argv[2]
text = page.read_text(encoding="utf-8")
if "<!-- drivefx:begin erratum" not in text:
    anchor = "**What changes.**"
    assert anchor in text, f"{page}: no {anchor!r} paragraph to put the erratum block before"
    block = f"<!-- drivefx:begin erratum {other} -->\n<!-- drivefx:end erratum -->\n\n"
    page.write_text(text.replace(anchor, block + anchor, 1), encoding="utf-8")
EOF
"$PY" benchmarks/results_page.py results/paper-cpu docs/results.md
"$PY" benchmarks/bn_ablation_table.py --studies "$STUDIES" --committed "$OLD" --fix "$STUDY" \
  --out benchmarks/results/bn_ablation
"$PY" -m pytest -q tests/test_results_page.py tests/test_report_readonly.py tests/test_newcomer_cli.py tests/test_report.py
echo "finish_issue24: done; now write the erratum's new rows and verdict in docs/results.md by hand."
