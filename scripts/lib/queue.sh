# Shared by the comparison scripts: run `gyro-server train` commands JOBS at a time.
# Needs $bin (the gyro-server binary) and $JOBS. Source it; do not run it.

# One run: `run DIR train-arguments…`; skipped when DIR already holds a finished run.
run() {
  local dir=$1; shift
  if [ -f "$dir/report.json" ]; then return 0; fi
  local t0; t0=$(date +%s)
  if "$bin" train --out "$dir" "$@" > "$dir.log" 2>&1; then
    echo "$(basename "$dir"): $(( $(date +%s) - t0 )) s"
  else
    echo "run $dir failed, see $dir.log" >&2
    return 1
  fi
}

# Queues one run (`enqueue DIR train-arguments…`); `drain` runs the queue JOBS at a time and
# fails if any run failed.
queue=()
enqueue() { queue+=("$(printf '%q ' "$@")"); }
drain() {
  local failed=0
  for cmd in "${queue[@]}"; do
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || failed=1; done
    eval "run $cmd" &
  done
  while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || failed=1; done
  queue=()
  [ "$failed" = 0 ] || { echo "some runs failed" >&2; exit 1; }
}
