#!/usr/bin/env bash
# The synthetic self-calibration benchmark: fixed vs predicted K x ResNet vs MHA-ResNet pose
# (ResNet-18 depth, no flow nets) x 3 seeds on data=synthetic_bench, scored on its held-out
# test sequences; about 32 min on 2 CPU cores (two runs side by side, one thread each).
# Finished runs are skipped on a rerun.
#   bash experiments/synthetic_bench.sh [KEY=VALUE ...]   (Hydra overrides for every run)
# Environment: OUT (default runs/synthetic_bench), SEEDS (0,1,2), ROWS (all), THREADS (2, in
# all), JOBS (2 runs at a time), PYTHON (python).
set -euo pipefail
OUT=${OUT:-runs/synthetic_bench}
SEEDS=${SEEDS:-0,1,2}
ROWS=${ROWS:-fixedK_resnet,fixedK_mha,predK_resnet,predK_mha}
THREADS=${THREADS:-2}
JOBS=${JOBS:-2}
PYTHON=${PYTHON:-python}
# spinning OpenMP threads slow every step badly on shared cores
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
"$PYTHON" -m endosfm3d.synthetic_bench --out "$OUT" --seeds "$SEEDS" --rows "$ROWS" \
  --threads "$THREADS" --jobs "$JOBS" "$@"
