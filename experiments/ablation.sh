#!/usr/bin/env bash
# The paper's ablation on SCARED (DARES data and split): adapter x pose net x intrinsics, the
# rest as in EndoSfM3D; writes runs/tables/ablation/table_depth.{md,tex,png}. The full 2x2x2
# factorial as one multirun (or SLURM array) is `make sweep ARGS="data.root=$SCARED_ROOT"`.
#   SCARED_ROOT=/data/SCARED bash experiments/ablation.sh
source "$(dirname "$0")/common.sh"
need SCARED_ROOT
OUT=$RUNS/ablation

# row 1: LoRA, ResNet pose, fixed K
train "$OUT" scared "$SCARED_ROOT" +experiment=lora_resnet_fixedK
# row 2: LoRA, ResNet pose, predicted K
train "$OUT" scared "$SCARED_ROOT" +experiment=lora_resnet_predK
# row 3: LoRA, MHA-ResNet pose, fixed K
train "$OUT" scared "$SCARED_ROOT" +experiment=lora_mha_fixedK
# row 4: DoRA, MHA-ResNet pose, fixed K
train "$OUT" scared "$SCARED_ROOT" +experiment=dora_mha_fixedK
# row 5: DoRA, MHA-ResNet pose, predicted K (EndoSfM3D; paper: AbsRel 0.050)
train "$OUT" scared "$SCARED_ROOT" +experiment=dora_mha_predK

evaluate "$OUT" scared "$SCARED_ROOT"
table "$OUT" scared depth,pose lora_resnet_fixedK,lora_resnet_predK,lora_mha_fixedK,dora_mha_fixedK,dora_mha_predK
