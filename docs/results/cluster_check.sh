#!/usr/bin/env bash
# The sweeps on a Dask cluster started by the distributed command line against the same
# commands in one process (README, "Running on a cluster"):
#
#     bash docs/results/cluster_check.sh OUTPUT_DIR [PYTHON] [CHECKS]
#
# starts `dask scheduler` (a free port: --port 0, its address read from a scheduler
# file) and `dask worker ADDRESS --nworkers 2 --nthreads 1`, runs `fwfs-rt e2e --quick`
# and the three studies `compare-sensors`, `unseen-modes`, `nonlinear` (their defaults)
# once with `--scheduler ADDRESS` and once with `--workers 1`, and compares their files
# byte for byte (cmp). Writes OUTPUT_DIR/cluster_check.md (the commands, the wall times,
# the comparisons) and copies the studies' one-process outputs (CSV, figures, tables) to
# OUTPUT_DIR. The scheduler and the workers are ended on exit, also on failure.
# `python -m dask` is the `dask` command and `python -m fwfs_rt` the `fwfs-rt` command,
# of the interpreter PYTHON (default: python). CHECKS: the commands to run, of
# "e2e compare-sensors unseen-modes nonlinear" (the default: all).
set -euo pipefail
OUT=${1:?usage: cluster_check.sh OUTPUT_DIR [PYTHON]}
PY=${2:-python}
CHECKS=${3:-e2e compare-sensors unseen-modes nonlinear}
case $PY in */*) PY=$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY") ;; esac   # absolute
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
WORK=$(mktemp -d)
PIDS=()
cleanup() {
  for pid in "${PIDS[@]}"; do kill -TERM -- "-$pid" 2>/dev/null || true; done
  sleep 2
  for pid in "${PIDS[@]}"; do kill -KILL -- "-$pid" 2>/dev/null || true; done
  rm -rf "$WORK"
}
trap cleanup EXIT

cd "$WORK"
setsid "$PY" -m dask scheduler --host 127.0.0.1 --port 0 --dashboard-address :0 --scheduler-file "$WORK/scheduler.json" \
  >"$WORK/scheduler.log" 2>&1 &
PIDS+=($!)
for _ in $(seq 600); do [ -s "$WORK/scheduler.json" ] && break; sleep 0.2; done
[ -s "$WORK/scheduler.json" ] || { cat "$WORK/scheduler.log"; echo "no scheduler" >&2; exit 1; }
sleep 0.2
ADDRESS=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['address'])" "$WORK/scheduler.json")
setsid "$PY" -m dask worker "$ADDRESS" --nworkers 2 --nthreads 1 --dashboard-address :0 \
  >"$WORK/worker.log" 2>&1 &
PIDS+=($!)
"$PY" - "$ADDRESS" <<'EOF'
import sys
from distributed import Client
with Client(sys.argv[1], timeout=60) as c:
    c.wait_for_workers(2, timeout=300)
    assert sorted(w["nthreads"] for w in c.scheduler_info()["workers"].values()) == [1, 1]
EOF

MD="$OUT/cluster_check.md"
{
  echo "# Sweeps on a cluster of the Dask command line against one process"
  echo
  echo "Made by \`bash docs/results/cluster_check.sh docs/results${3:+ PYTHON '$CHECKS'}\` on $(date -u '+%Y-%m-%d %H:%M UTC')"
  echo "($(nproc) cores, load average at the start $(cut -d' ' -f1-3 /proc/loadavg), shared with other jobs)."
  echo "The cluster: \`dask scheduler --host 127.0.0.1 --port 0 --dashboard-address :0 --scheduler-file scheduler.json\`"
  echo "(address $ADDRESS) and \`dask worker $ADDRESS --nworkers 2 --nthreads 1 --dashboard-address :0\`"
  echo "(\`python -m dask\` of the package's interpreter); each command below ran once with"
  echo "\`--scheduler $ADDRESS\` and once with \`--workers 1\` (in one process), and their files were compared"
  echo "with \`cmp\` (byte for byte)."
  echo
  echo "| command | files compared | equal | wall on the cluster [s] | wall in one process [s] |"
  echo "|---|---|---|---:|---:|"
} >"$MD"

STATUS=0
check() {    # check NAME "FILES" ARGS...: run both ways, compare the files
  local name=$1 files=$2
  shift 2
  case " $CHECKS " in *" $name "*) ;; *) return 0 ;; esac
  local t0 t1 t2 verdict=yes
  t0=$(date +%s.%N)
  "$PY" -m fwfs_rt "$@" --scheduler "$ADDRESS" --output "$WORK/cluster/$name" >"$WORK/$name.cluster.txt"
  t1=$(date +%s.%N)
  "$PY" -m fwfs_rt "$@" --workers 1 --output "$WORK/local/$name" >"$WORK/$name.local.txt"
  t2=$(date +%s.%N)
  for f in $files; do
    cmp "$WORK/cluster/$name/$f" "$WORK/local/$name/$f" || { verdict=NO; STATUS=1; }
  done
  printf '| `fwfs-rt %s` | %s | %s | %.0f | %.0f |\n' "$*" "$(echo $files | sed 's/ /, /g')" "$verdict" \
    "$(awk "BEGIN {print $t1 - $t0}")" "$(awk "BEGIN {print $t2 - $t1}")" >>"$MD"
}
check e2e "e2e.csv e2e_table.md" e2e --quick
check compare-sensors "sensor_comparison.csv" compare-sensors
check unseen-modes "unseen_modes.csv" unseen-modes
check nonlinear "nonlinear.csv" nonlinear

{
  echo
  echo "The e2e's \`e2e.json\` and figure hold the runs' timings and are not compared; the studies'"
  echo "figures (PNG) carry matplotlib's metadata, their CSVs the numbers."
  echo "The wall times include starting the interpreter and, in one process, nothing else; on the"
  echo "cluster the workers were started once, before."
  for name in compare-sensors unseen-modes nonlinear; do
    [ -f "$WORK/$name.local.txt" ] || continue
    echo
    echo "## \`fwfs-rt $name\` (one process)"
    echo
    grep '^|' "$WORK/$name.local.txt"
  done
  if [ -f "$WORK/e2e.local.txt" ]; then
    echo
    echo "## \`fwfs-rt e2e --quick\` (one process)"
    echo
    grep '^|' "$WORK/e2e.local.txt"
  fi
} >>"$MD"
for f in compare-sensors/sensor_comparison.csv compare-sensors/sensor_comparison.png \
         compare-sensors/sensor_residuals.png unseen-modes/unseen_modes.csv unseen-modes/unseen_modes.png \
         nonlinear/nonlinear.csv nonlinear/nonlinear.png; do
  [ -f "$WORK/local/$f" ] && cp "$WORK/local/$f" "$OUT/"
done
echo "wrote $MD"
exit $STATUS
