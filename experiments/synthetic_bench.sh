#!/usr/bin/env bash
# The synthetic self-calibration benchmark: every intrinsics row (fixed K, the paper's per-pair
# head, one camera per video by gradient descent, the shipped self-calibration) as a Hydra
# multirun over seeds (and initial focal lengths), each run scored on the held-out test
# sequences by `python -m endosfm3d.eval`, COLMAP on the same sequences, then the tables.
#   bash experiments/synthetic_bench.sh [KEY=VALUE ...]   (Hydra overrides for every run)
# Environment: OUT (runs/synthetic_bench, or runs/synthetic_bench_quick with QUICK=1), SEEDS
# (0,1,2; 0 with QUICK=1), INITS (initial f / W of the learnable rows: 0.533,1.025 = 0.65x and
# 1.25x the true 0.82; 0.533 with QUICK=1), QUICK (1: the 64x80 quick variant), JOBS (2
# trainings, then 2 evals, side by side, one thread each), ROWS (uncalibrated,global,fixed,
# predicted: which intrinsics rows to train), ZOOM_KNOTS (4: the learnable rows' second eval,
# with a fitted zoom profile; 0 for none), UNEXPLAINED (the evals'
# eval.calibration.unexplained_fraction; empty: the eval's default, 0.3; the frame pairs' fit
# only), METHOD (the evals' eval.calibration.method; empty: the eval's default, tracks;
# photometric: the frame pairs, as the README's tables before "The tracks by default" were
# scored), PYTHON (python).
# A re-launch trains only what is missing (skip_finished=true) and resumes unfinished runs
# (ckpt_path=auto); runs already evaluated are not evaluated again.
set -euo pipefail
QUICK=${QUICK:-0}
if [ "$QUICK" = 1 ]; then
  # one seed, one wrong initial focal: every row in under half an hour here
  EXPERIMENT=synthetic_bench_quick
  SEEDS=${SEEDS:-0}
  INITS=${INITS:-0.533}
else
  EXPERIMENT=synthetic_bench
  SEEDS=${SEEDS:-0,1,2}
  INITS=${INITS:-0.533,1.025}
fi
OUT=${OUT:-runs/$EXPERIMENT}
JOBS=${JOBS:-2}
ROWS=${ROWS:-uncalibrated,global,fixed,predicted}
ZOOM_KNOTS=${ZOOM_KNOTS:-4}
UNEXPLAINED=${UNEXPLAINED:-}
METHOD=${METHOD:-}
PYTHON=${PYTHON:-python}
# spinning OpenMP threads slow every step badly on shared cores
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
bench() { "$PYTHON" experiments/synthetic_bench.py "$@"; }

# one training per row, seed and initial focal (synthetic_bench.py says which rows have a
# camera to start from each initial focal, and refuses a bad ROWS, INITS, ZOOM_KNOTS, JOBS or
# UNEXPLAINED before any training); the rows run in JOBS parallel lanes (row i in lane i mod JOBS), each a
# Hydra multirun over the seeds with one torch thread (at these image sizes one process cannot
# keep two cores busy)
listed=$(bench rows --rows "$ROWS" --inits "$INITS" --zoom-knots "$ZOOM_KNOTS" --jobs "$JOBS" \
  --unexplained-fraction "$UNEXPLAINED")
mapfile -t rows <<< "$listed"
train_rows() {  # train_rows ROW...: the rows one after the other
  local row
  for row in "$@"; do
    # shellcheck disable=SC2086
    OMP_NUM_THREADS=1 "$PYTHON" -m endosfm3d.train -m +experiment=$EXPERIMENT $row \
      seed="$SEEDS" skip_finished=true ckpt_path=auto "hydra.sweep.dir='$OUT'" \
      "~callbacks.images" "${overrides[@]}"
  done
}
overrides=("$@")
mkdir -p "$OUT"
bench render "$OUT" --experiment "$EXPERIMENT"
lanes=()
for ((lane = 0; lane < JOBS; lane++)); do
  mine=()
  for ((i = lane; i < ${#rows[@]}; i += JOBS)); do mine+=("${rows[$i]}"); done
  train_rows "${mine[@]}" > "$OUT/lane$lane.log" 2>&1 &
  lanes+=($!)
done
status=0
for pid in "${lanes[@]}"; do wait "$pid" || status=1; done
if [ "$status" != 0 ]; then
  echo "a training lane failed: see $OUT/lane*.log" >&2
  exit 1
fi

# the test protocol for every run not yet evaluated, and for a row with a camera the same with
# a fitted zoom profile of ZOOM_KNOTS knots (see synthetic_bench.py evaluate), JOBS side by side
bench evaluate "$OUT" --zoom-knots "$ZOOM_KNOTS" --jobs "$JOBS" \
  --unexplained-fraction "$UNEXPLAINED" --calibration-method "$METHOD"

bench colmap "$OUT" --experiment "$EXPERIMENT" --inits "$INITS"
bench table "$OUT" --experiment "$EXPERIMENT"
