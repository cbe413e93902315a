#!/usr/bin/env bash
# Reliability of the test suite: RUNS full runs of scripts/test on a fresh clone of this
# checkout's HEAD, optionally with BUSY background busy loops keeping the cores loaded.
# Prints one line per run and a final count; a measurement, not a test (nothing here is in CI).
#
#   bench/suite_under_load.sh [RUNS] [BUSY]      e.g. bench/suite_under_load.sh 5 0
#                                                     bench/suite_under_load.sh 3 2
# The busy loops are started and ended by their own PIDs; the clone is removed at the end.
set -uo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-5}
BUSY=${2:-0}
work=$(mktemp -d /tmp/hyst_adaptive_suite.XXXXXX)
git clone -q . "$work/clone"
busy_pids=()
cleanup() {
  for p in "${busy_pids[@]}"; do kill "$p" 2>/dev/null; done
  rm -rf "$work"
}
trap cleanup EXIT
for _ in $(seq 1 "$BUSY"); do
  python3 -c 'while True: pass' &
  busy_pids+=("$!")
done
echo "suite: $RUNS run(s) of scripts/test on a fresh clone of $(git rev-parse --short HEAD)," \
     "$BUSY busy loop(s), $(nproc) cores, $(date -u +%Y-%m-%dT%H:%MZ)"
fails=0
for i in $(seq 1 "$RUNS"); do
  start=$(date +%s)
  (cd "$work/clone" && scripts/test -q -p no:cacheprovider) > "$work/run$i.log" 2>&1
  rc=$?
  secs=$(( $(date +%s) - start ))
  summary=$(grep -E "^[0-9]+ (passed|failed)|passed|failed" "$work/run$i.log" | tail -1)
  echo "run $i: exit $rc in ${secs} s: $summary"
  if [ "$rc" -ne 0 ]; then
    fails=$((fails + 1))
    grep -E "^(FAILED|ERROR) " "$work/run$i.log" | sed 's/^/    /'
    cp "$work/run$i.log" "/tmp/hyst_adaptive_suite_failed_run$i.log"
    echo "    (log kept in /tmp/hyst_adaptive_suite_failed_run$i.log)"
  fi
done
echo "suite: $((RUNS - fails)) of $RUNS run(s) passed"
[ "$fails" -eq 0 ]
