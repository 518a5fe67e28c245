#!/usr/bin/env bash
# The synthetic self-calibration benchmark: every intrinsics row (fixed K, the paper's per-pair
# head, one camera per video by gradient descent, the shipped self-calibration) as a Hydra
# multirun over seeds (and initial focal lengths), each run scored on the held-out test
# sequences by `python -m endosfm3d.eval`, COLMAP on the same sequences, then the tables.
#   bash experiments/synthetic_bench.sh [KEY=VALUE ...]   (Hydra overrides for every run)
# Environment: OUT (runs/synthetic_bench, or runs/synthetic_bench_quick with QUICK=1), SEEDS
# (0,1,2), INITS (initial f / W of the learnable rows: 0.533,1.025 = 0.65x and 1.25x the true
# 0.82), QUICK (1: the 64x80 quick variant), JOBS (2 trainings side by side, one thread each),
# ROWS (uncalibrated,global,fixed,predicted: which intrinsics rows to train), ZOOM_KNOTS (4:
# the learnable rows' second eval, with a fitted zoom profile; 0 for none), PYTHON (python).
# A re-launch trains only what is missing (skip_finished=true) and resumes unfinished runs
# (ckpt_path=auto); runs already evaluated are not evaluated again.
set -euo pipefail
QUICK=${QUICK:-0}
EXPERIMENT=synthetic_bench
[ "$QUICK" = 1 ] && EXPERIMENT=synthetic_bench_quick
OUT=${OUT:-runs/$EXPERIMENT}
SEEDS=${SEEDS:-0,1,2}
INITS=${INITS:-0.533,1.025}
JOBS=${JOBS:-2}
ROWS=${ROWS:-uncalibrated,global,fixed,predicted}
ZOOM_KNOTS=${ZOOM_KNOTS:-4}
if ! [[ "$ZOOM_KNOTS" =~ ^[0-9]+$ ]] || [ "$ZOOM_KNOTS" -eq 1 ]; then
  echo "ZOOM_KNOTS: 0 (no zoom profile) or at least 2 knots, got '$ZOOM_KNOTS'" >&2
  exit 2
fi
PYTHON=${PYTHON:-python}
# spinning OpenMP threads slow every step badly on shared cores
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}

# one training per row, seed and initial focal; the rows run in JOBS parallel lanes (row i in
# lane i mod JOBS), each a Hydra multirun over the seeds with one torch thread (at these image
# sizes one process cannot keep two cores busy)
rows=()
IFS=, read -r -a inits <<< "$INITS"
IFS=, read -r -a row_names <<< "$ROWS"
for name in "${row_names[@]}"; do
  case "$name" in
    uncalibrated | global)
      for init in "${inits[@]}"; do
        rows+=("model/intrinsics=$name model.camera.initial_focal=$init")
      done ;;
    fixed | predicted) rows+=("model/intrinsics=$name") ;;
    *) echo "ROWS: unknown row '$name' (uncalibrated, global, fixed, predicted)" >&2; exit 2 ;;
  esac
done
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
"$PYTHON" experiments/synthetic_bench.py render "$OUT" --experiment "$EXPERIMENT"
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

# the test protocol for every run: test-time calibration of a learnable camera starts from
# the training's own (wrong) initial focal; a learnable row is scored again with a fitted
# zoom profile of ZOOM_KNOTS knots (0: not), whose per-frame focal the table's zoom columns
# report (one focal per video has no correlation with the truth to report)
while IFS= read -r run; do
  if [ ! -f "$run/eval/metrics.json" ]; then
    "$PYTHON" -m endosfm3d.eval "ckpt_path='$run/checkpoints/last.ckpt'" \
      eval.calibration.initial_focal=prior "hydra.run.dir='$run/eval'" < /dev/null
  fi
  if [ "$ZOOM_KNOTS" -gt 0 ] && [ ! -f "$run/eval_zoom/metrics.json" ] \
    && grep -Eq 'model/intrinsics=(uncalibrated|global)' "$run/metrics.json"; then
    "$PYTHON" -m endosfm3d.eval "ckpt_path='$run/checkpoints/last.ckpt'" \
      eval.calibration.initial_focal=prior eval.calibration.zoom_knots="$ZOOM_KNOTS" \
      "hydra.run.dir='$run/eval_zoom'" < /dev/null
  fi
done < <(find "$OUT" -name metrics.json -not -path "*/eval/*" -not -path "*/eval_zoom/*" \
  -not -path "*/colmap/*" -exec dirname {} \; | sort)

"$PYTHON" experiments/synthetic_bench.py colmap "$OUT" --experiment "$EXPERIMENT" --inits "$INITS"
"$PYTHON" experiments/synthetic_bench.py table "$OUT" --experiment "$EXPERIMENT"
