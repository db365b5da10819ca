#!/usr/bin/env bash
# Issue #24's background runs, in order, resumable (rerun this after a session stop):
# the correction study (all five arms x 5 seeds, benchmarks/run_study_fix.sh), then the
# BatchNorm ablation's resnet18 under train and mobilenet_v3_small under calibrate
# (seeds 1-2). Scripts run from a snapshot copy: bash reads a script while it runs, so
# editing the checkout's copy under a running study breaks it.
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
PIN=$PIN_FIX STUDY=$S/paper-cpu-fix REUSE=$S/bn-group-mobilenet_v3_small bash "$R/run_study_fix.sh" >> "$S/paper-cpu-fix.log" 2>&1
echo "$(date -u +%FT%TZ) correction study rc $?"
PIN=$PIN_FIX MODE=train EXTRACTOR=resnet18 SEEDS=1 STUDY=$S/bn-train-resnet18 bash "$R/run_bn_ablation.sh" >> "$S/bn-train-resnet18.log" 2>&1
echo "$(date -u +%FT%TZ) resnet18 train rc $?"
PIN=$PIN_CAL MODE=calibrate EXTRACTOR=mobilenet_v3_small SEEDS=3 STUDY=$S/bn-calibrate-mobilenet_v3_small bash "$R/run_bn_ablation.sh" >> "$S/bn-calibrate-mobilenet_v3_small.log" 2>&1
echo "$(date -u +%FT%TZ) mobilenet calibrate rc $?"
