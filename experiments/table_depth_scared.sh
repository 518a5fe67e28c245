#!/usr/bin/env bash
# Depth on SCARED (the paper's depth table, SCARED part): train every row with SEEDS, evaluate
# on the SCARED test split (median scaling), write runs/tables/scared/table_depth.{md,tex,png}.
#   SCARED_ROOT=/data/SCARED bash experiments/table_depth_scared.sh
# Endo-SfM and Endo-FASt3r rows are not reimplemented (score their predictions with
# `python -m endosfm3d.eval ext_depth=...`).
source "$(dirname "$0")/common.sh"
need SCARED_ROOT
OUT=$RUNS/scared

# row "Monodepth2" (paper: AbsRel 0.069)
train "$OUT" scared "$SCARED_ROOT" +experiment=monodepth2
# row "AF-SfMLearner" (paper: AbsRel 0.059)
train "$OUT" scared "$SCARED_ROOT" +experiment=af_sfmlearner
# row "DARES" (paper: AbsRel 0.052)
train "$OUT" scared "$SCARED_ROOT" +experiment=dares
# row "EndoDAC" (paper: AbsRel 0.052)
train "$OUT" scared "$SCARED_ROOT" +experiment=endodac
# row "EndoSfM3D (ours)" (paper: AbsRel 0.050, SqRel 0.389, RMSE 4.749, RMSElog 0.070)
train "$OUT" scared "$SCARED_ROOT" +experiment=dora_mha_predK

evaluate "$OUT" scared "$SCARED_ROOT"
table "$OUT" scared depth monodepth2,af_sfmlearner,dares,endodac,dora_mha_predK
