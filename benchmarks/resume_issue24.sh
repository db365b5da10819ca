#!/usr/bin/env bash
# Issue #24's background runs, resumable (rerun this after a session stop), in two lanes
# so that neither of the machine's 2 cores idles while the correction study's last trial
# (a resnet18 seed, ~2.5 h alone) runs:
#   lane 1: the correction study (benchmarks/run_study_fix.sh: trials, robustness, report),
#           then the BatchNorm ablation's mobilenet_v3_small under calibrate, seeds 1-2;
#   lane 2: once the correction study has at most one trial left to finish, the
#           ablation's resnet18 seed 0 under train, then under calibrate.
# Scripts run from a snapshot copy: bash reads a script while it runs, so editing the
# checkout's copy under a running study breaks it.
#   nohup setsid bash benchmarks/resume_issue24.sh >> /work/studies/resume_issue24.log 2>&1 &
set -u
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
if [ -z "${DRIVEFX_RESUME_COPY:-}" ]; then  # run a copy of this script and its helpers
  R=$(mktemp -d /tmp/drivefx-issue24-XXXX)
  cp "$HERE/resume_issue24.sh" "$HERE/run_study_fix.sh" "$HERE/run_bn_ablation.sh" "$HERE/sittings.sh" "$R/"
  DRIVEFX_RESUME_COPY=1 exec bash "$R/resume_issue24.sh" "$@"
fi
R=$HERE
S=${STUDIES:-/work/studies}
PIN_FIX=${PIN_FIX:-/work/pin9}     # f2441b7: the correction study's commit
PIN_CAL=${PIN_CAL:-/work/pin7}     # e345c54: the calibrate arm's commit (its seed 0 ran there)
FIX=$S/paper-cpu-fix
say() { echo "$(date -u +%FT%TZ) $*"; }
# A run of the correction study started by an earlier copy of this script may still be
# going: wait for it rather than start a second one beside it.
while pgrep -f "run_study_fix.sh" > /dev/null; do sleep 60; done
left() {  # trials of the correction study not finished yet (all of them before it is planned)
  python3 - "$FIX" <<'PY'
import json, sys
from pathlib import Path
study = Path(sys.argv[1])
try:
    trials = json.loads((study / "study.json").read_text())["trials"]
except (OSError, ValueError, KeyError):
    print(99)
else:
    print(sum(not (study / t["folder"] / "evaluation.json").is_file() for t in trials))
PY
}
(
  until [ "$(left)" -le 1 ]; do sleep 120; done
  say "lane 2: correction study has $(left) trial(s) left; resnet18 ablation starts"
  PIN=$PIN_FIX MODE=train EXTRACTOR=resnet18 SEEDS=1 STUDY=$S/bn-train-resnet18 bash "$R/run_bn_ablation.sh" >> "$S/bn-train-resnet18.log" 2>&1
  say "resnet18 train rc $?"
  PIN=$PIN_FIX MODE=calibrate EXTRACTOR=resnet18 SEEDS=1 STUDY=$S/bn-calibrate-resnet18 bash "$R/run_bn_ablation.sh" >> "$S/bn-calibrate-resnet18.log" 2>&1
  say "resnet18 calibrate rc $?"
) &
PIN=$PIN_FIX STUDY=$FIX REUSE=$S/bn-group-mobilenet_v3_small bash "$R/run_study_fix.sh" >> "$S/paper-cpu-fix.log" 2>&1
say "correction study rc $?"
PIN=$PIN_CAL MODE=calibrate EXTRACTOR=mobilenet_v3_small SEEDS=3 STUDY=$S/bn-calibrate-mobilenet_v3_small bash "$R/run_bn_ablation.sh" >> "$S/bn-calibrate-mobilenet_v3_small.log" 2>&1
say "mobilenet calibrate rc $?"
wait
say "all of issue #24's runs have ended"
