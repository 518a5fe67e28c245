#!/usr/bin/env bash
# Intrinsics (the paper's intrinsics table): % error of the median predicted fx, fy, cx, cy
# against the GT K, for the rows that predict K, on the SCARED trajectories and the C3VD test
# sequences (pinhole GT fx = fy = 769.24, cx 679.54, cy 543.97 at native size). Reuses the runs
# of table_depth_scared.sh and table_depth_c3vd.sh and trains the missing ones.
#   SCARED_ROOT=/data/SCARED C3VD_ROOT=/data/C3VD bash experiments/table_intrinsics.sh
source "$(dirname "$0")/common.sh"
need SCARED_ROOT
need C3VD_ROOT

for dataset in scared c3vd; do
  OUT=$RUNS/$dataset
  ROOT=$SCARED_ROOT
  [ "$dataset" = c3vd ] && ROOT=$C3VD_ROOT
  # row "EndoDAC"
  [ -d "$OUT/+experiment=endodac" ] || train "$OUT" "$dataset" "$ROOT" +experiment=endodac
  # row "EndoSfM3D (ours)" (paper: focal error < 2 %, principal point < 10 %)
  [ -d "$OUT/+experiment=dora_mha_predK" ] || train "$OUT" "$dataset" "$ROOT" +experiment=dora_mha_predK
  evaluate "$OUT" "$dataset" "$ROOT"
  table "$OUT" "$dataset" intrinsics endodac,dora_mha_predK
done
