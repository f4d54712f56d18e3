# Shared by the two-worker scripts in recipes/ (sourced, after OUT and PY are set): each
# stage's wall time to OUT/timings.txt, waiting on the background workers, and a dataset's
# number of training episodes. With RESUME=1 (for scripts that check `finished STAGE` before
# each stage) the stages already in OUT/timings.txt stay there and the clock goes on from the
# last one's time; otherwise the file starts empty.
t0=$(date +%s)
if [ "${RESUME:-0}" = 1 ] && [ -s "$OUT/timings.txt" ]; then
  t0=$(( t0 - $(tail -n 1 "$OUT/timings.txt" | cut -d' ' -f2) ))
else
  : > "$OUT/timings.txt"
fi
stage() { echo "$1 $(( $(date +%s) - t0 )) s" >> "$OUT/timings.txt"; }
finished() { grep -q "^$1 " "$OUT/timings.txt"; }  # STAGE: done in this OUT (only ever with RESUME=1)
wait_all() {  # every background worker, failing where one failed (a plain `wait` returns 0)
  local pid
  for pid in $(jobs -p); do wait "$pid" || { echo "a worker failed: see $OUT/*.log" >&2; exit 1; }; done
}
training_episodes() {  # DATASET
  $PY -c "import sys, numpy as np; print(int(np.load(sys.argv[1], allow_pickle=False)['train_episodes']))" "$1"
}
