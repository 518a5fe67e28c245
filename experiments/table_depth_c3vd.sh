#!/usr/bin/env bash
# Depth on C3VD (the paper's depth table, C3VD part): every row trained on the C3VD training
# sequences (Paruchuri et al. split) with SEEDS, evaluated on its test sequences; writes
# runs/tables/c3vd/table_depth.{md,tex,png}.
#   C3VD_ROOT=/data/C3VD bash experiments/table_depth_c3vd.sh
source "$(dirname "$0")/common.sh"
need C3VD_ROOT
OUT=$RUNS/c3vd

# row "Monodepth2"
train "$OUT" c3vd "$C3VD_ROOT" +experiment=monodepth2
# row "AF-SfMLearner"
train "$OUT" c3vd "$C3VD_ROOT" +experiment=af_sfmlearner
# row "DARES"
train "$OUT" c3vd "$C3VD_ROOT" +experiment=dares
# row "EndoDAC"
train "$OUT" c3vd "$C3VD_ROOT" +experiment=endodac
# row "EndoSfM3D (ours)" (paper: AbsRel 0.058, SqRel 0.333, RMSE 4.413, RMSElog 0.076)
train "$OUT" c3vd "$C3VD_ROOT" +experiment=dora_mha_predK

evaluate "$OUT" c3vd "$C3VD_ROOT"
table "$OUT" c3vd depth monodepth2,af_sfmlearner,dares,endodac,dora_mha_predK
