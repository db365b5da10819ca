#!/usr/bin/env bash
# Run (or resume) the committed results study (docs/results.md) from a checkout pinned
# at one commit, and log each sitting's wall time, so the study's total wall time is
# the sum of its sittings (a sitting cut off by a kill keeps its last heartbeat).
#
#   git worktree add --detach /work/pin3 <commit>        # the commit recorded in the log
#   PIN=/work/pin3 STUDY=/work/studies/paper-cpu bash benchmarks/run_results_study.sh
#
# Rerun the same command after an interruption: finished trials are skipped, the others
# resume from their last checkpoint. The log is $STUDY.sittings.csv (beside the study).
set -uo pipefail
PIN=${PIN:?PIN: the pinned checkout}
STUDY=${STUDY:?STUDY: the study folder}
PY=${PY:-/work/main/.venv/bin/python}
commit=$(git -C "$PIN" rev-parse HEAD)
log="$STUDY.sittings.csv"
[ -f "$log" ] || echo "start,last_seen,wall_s,exit,commit" > "$log"
start=$(date -u +%FT%TZ); t0=$(date +%s)
beat() {  # one line per sitting, rewritten every 30 s: survives a SIGKILL of this script
  local rc=$1
  grep -v "^$start," "$log" > "$log.tmp"; mv "$log.tmp" "$log"
  echo "$start,$(date -u +%FT%TZ),$(( $(date +%s) - t0 )),$rc,$commit" >> "$log"
}
( while sleep 30; do beat running; done ) & beater=$!
cd "$PIN" && SDL_VIDEODRIVER=offscreen PYTHONPATH="$PIN" "$PY" -m drivefx_core.cli.main compare \
  --config configs/paper-cpu.toml --out "$STUDY" --jobs 2 --no-progress
rc=$?
kill $beater 2>/dev/null
beat $rc
exit $rc
