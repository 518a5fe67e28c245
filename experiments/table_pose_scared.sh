#!/usr/bin/env bash
# Pose on the two SCARED test trajectories (the paper's pose table: 5-frame snippet ATE of
# trajectory 1 = dataset5/keyframe4 and trajectory 2 = dataset3/keyframe4). The rows are the
# models of table_depth_scared.sh, whose SCARED evaluation also scores both trajectories; this
# trains and evaluates whatever is missing, then writes runs/tables/scared/table_pose.{md,tex,png}.
#   SCARED_ROOT=/data/SCARED bash experiments/table_pose_scared.sh
source "$(dirname "$0")/common.sh"
need SCARED_ROOT
OUT=$RUNS/scared

[ -d "$OUT" ] || bash "$(dirname "$0")/table_depth_scared.sh"
# rows Monodepth2, AF-SfMLearner, DARES, EndoDAC, EndoSfM3D (paper: ATE 0.0791 traj 1, 0.0529 traj 2)
evaluate "$OUT" scared "$SCARED_ROOT"
table "$OUT" scared pose monodepth2,af_sfmlearner,dares,endodac,dora_mha_predK
