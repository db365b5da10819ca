# Sourced by the long-study scripts (run_bn_ablation.sh, run_study_fix.sh): one row per
# sitting in $STUDY.sittings.csv (start, last seen, wall seconds, exit, commit), kept up
# to date every 30 s while the sitting runs, so a sitting the session stop ends still
# has its wall time.
#   sittings_start "$STUDY" "$PIN"   ...   sittings_end $rc
sittings_start() {
  _sit_log="$1.sittings.csv"
  _sit_commit=$(git -C "$2" rev-parse HEAD)
  mkdir -p "$(dirname "$1")"
  [ -f "$_sit_log" ] || echo "start,last_seen,wall_s,exit,commit" > "$_sit_log"
  _sit_start=$(date -u +%FT%TZ); _sit_t0=$(date +%s)
  ( while sleep 30; do _sit_beat running; done ) & _sit_beater=$!
}
_sit_beat() {
  grep -v "^$_sit_start," "$_sit_log" > "$_sit_log.tmp"; mv "$_sit_log.tmp" "$_sit_log"
  echo "$_sit_start,$(date -u +%FT%TZ),$(( $(date +%s) - _sit_t0 )),$1,$_sit_commit" >> "$_sit_log"
}
sittings_end() {
  kill "$_sit_beater" 2>/dev/null
  _sit_beat "$1"
}
