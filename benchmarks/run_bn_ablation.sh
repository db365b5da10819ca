#!/usr/bin/env bash
# One arm of the BatchNorm ablation (docs/extractors.md, "BatchNorm from scratch"):
# EXTRACTOR under extractor.norm=MODE at the committed protocol (configs/paper-cpu.toml),
# seeds 0..SEEDS-1, with the speed options the committed study recorded for that arm
# pinned (so the modes differ in norm only), from a checkout pinned at one commit.
#
#   git worktree add --detach /work/pin6 <commit>
#   PIN=/work/pin6 MODE=train EXTRACTOR=mobilenet_v3_small SEEDS=3 \
#     STUDY=/work/studies/bn-train-mobilenet_v3_small bash benchmarks/run_bn_ablation.sh
#
# Rerun the same command after an interruption: finished trials are skipped, the others
# resume from their last checkpoint. Each sitting's wall time goes to $STUDY.sittings.csv.
# norm=freeze needs no run: it is the committed study's arm (results/paper-cpu).
set -uo pipefail
PIN=${PIN:?PIN: the pinned checkout}
STUDY=${STUDY:?STUDY: the study folder}
MODE=${MODE:?MODE: train | group | calibrate | ...}
EXTRACTOR=${EXTRACTOR:-mobilenet_v3_small}
SEEDS=${SEEDS:-3}
PY=${PY:-/work/main/.venv/bin/python}
case "$EXTRACTOR" in  # the committed study's planned speed options (results/paper-cpu/study.json)
  mobilenet_v3_small) PRECISION=fp32 ;;
  *) PRECISION=bf16 ;;
esac
. "$(dirname "${BASH_SOURCE[0]}")/sittings.sh"
sittings_start "$STUDY" "$PIN"
cd "$PIN" && SDL_VIDEODRIVER=offscreen PYTHONPATH="$PIN" "$PY" -m drivefx_core.cli.main compare \
  "$EXTRACTOR" --config configs/paper-cpu.toml --seeds "$SEEDS" --out "$STUDY" \
  --set extractor.norm="$MODE" --set extractor.precision="$PRECISION" \
  --set extractor.channels_last=true --set extractor.fused_adam=true \
  --no-progress --no-report
rc=$?
sittings_end $rc
exit $rc
