# Shared by the two-worker scripts in examples/ (sourced, after OUT and PY are set): each
# stage's wall time to OUT/timings.txt, waiting on the background workers, and a dataset's
# number of training episodes.
t0=$(date +%s)
: > "$OUT/timings.txt"
stage() { echo "$1 $(( $(date +%s) - t0 )) s" >> "$OUT/timings.txt"; }
wait_all() {  # every background worker, failing where one failed (a plain `wait` returns 0)
  local pid
  for pid in $(jobs -p); do wait "$pid" || { echo "a worker failed: see $OUT/*.log" >&2; exit 1; }; done
}
training_episodes() {  # DATASET
  $PY -c "import sys, numpy as np; print(int(np.load(sys.argv[1], allow_pickle=False)['train_episodes']))" "$1"
}
