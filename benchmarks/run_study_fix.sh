#!/usr/bin/env bash
# The correction of the committed study (issue #24, docs/results.md "Erratum"): every arm
# of it rerun at the committed protocol (configs/paper-cpu.toml, its five arms), seeds
# 0..4, with the speed options the committed study recorded pinned, from a checkout
# pinned at one commit. The new BatchNorm default changes two arms' networks
# (mobilenet_v3_small and resnet18 from scratch: norm=auto is group for them); the
# other three have the fingerprints of their committed trials, but the committed study
# ran on an Intel Xeon VM and another CPU trains the same fingerprint to other numbers
# (docs/reproducing-the-paper.md, "Same settings, another CPU"), so rerunning them puts
# every arm on one kind of machine, and gives every arm the per-update diagnostics the
# committed trials predate. The committed study's trained models were not kept, so its
# trials cannot be copied in. Finish it on the same kind of CPU (versions.json's cpu).
#
#   git worktree add --detach /work/pin9 <commit>
#   PIN=/work/pin9 STUDY=/work/studies/paper-cpu-fix \
#     REUSE=/work/studies/bn-group-mobilenet_v3_small bash benchmarks/run_study_fix.sh
#
# REUSE: study folders whose finished trials have the same fingerprint (the BatchNorm
# ablation's group arm is exactly this arm): they are copied in, and compare skips them
# because their fingerprint and checksums match (anything else would be rerun).
# Rerun the same command after an interruption: finished trials are skipped, the others
# resume from their last checkpoint. Each sitting's wall time goes to $STUDY.sittings.csv.
# When every trial is done, the same command goes on to the robustness matrix (the
# committed study's: every condition, 10 races a cell; finished cells are reused) and the
# report with its media. Then, by hand, in the checkout:
#   rm -rf results/paper-cpu && drivefx export $STUDY results/paper-cpu
#   python benchmarks/results_page.py results/paper-cpu docs/results.md
set -uo pipefail
PIN=${PIN:?PIN: the pinned checkout}
STUDY=${STUDY:?STUDY: the study folder}
REUSE=${REUSE:-}
JOBS=${JOBS:-2}
PY=${PY:-/work/main/.venv/bin/python}
for src in $REUSE; do
  for trial in "$src"/*/seed_*; do
    [ -f "$trial/evaluation.json" ] && [ -f "$trial/model.zip" ] || continue  # finished only
    dest="$STUDY/$(basename "$(dirname "$trial")")/$(basename "$trial")"
    [ -e "$dest" ] || { mkdir -p "$(dirname "$dest")"; cp -a "$trial" "$dest"; echo "reused $trial"; }
  done
done
. "$(dirname "${BASH_SOURCE[0]}")/sittings.sh"
sittings_start "$STUDY" "$PIN"
cd "$PIN" && SDL_VIDEODRIVER=offscreen PYTHONPATH="$PIN" "$PY" -m drivefx_core.cli.main compare \
  --config configs/paper-cpu.toml --seeds 5 --out "$STUDY" --jobs "$JOBS" \
  --set extractors.mobilenet_v3_small.precision=fp32 --set extractor.precision=bf16 \
  --set extractor.channels_last=true --set extractor.fused_adam=true \
  --no-progress --no-report
rc=$?
if [ $rc -eq 0 ]; then
  SDL_VIDEODRIVER=offscreen PYTHONPATH="$PIN" "$PY" -m drivefx_core.cli.main robustness "$STUDY" \
    --jobs "$JOBS" --no-report && \
  SDL_VIDEODRIVER=offscreen PYTHONPATH="$PIN" "$PY" -m drivefx_core.cli.main report "$STUDY" --media
  rc=$?
fi
sittings_end $rc
exit $rc
