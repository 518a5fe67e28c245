# @package _global_
# The synthetic self-calibration benchmark (bash experiments/synthetic_bench.sh): ResNet-18
# depth and pose, no flow nets, Monodepth2 loss, frames (0, -1, +1), depth normalised by its
# mean, motion refined by direct alignment in training, the disparity's mean anchored, 8 epochs
# of 228 steps at 128x160. Its rows are the intrinsics axis:
# model/intrinsics=fixed (the reference), predicted (the paper's per-pair head), global (one
# camera per video by gradient descent), uncalibrated (the shipped self-calibration), each from
# model.camera.initial_focal (0.533 = 0.65 x and 1.025 = 1.25 x the true 0.82).
defaults:
  - override /data: synthetic_bench
  - override /model/depth: resnet18
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: none
  - override /loss: monodepth2

task_name: synthetic_bench
trainer:
  accelerator: cpu
  max_epochs: 8
  check_val_every_n_epoch: 4
model:
  # the depth's mean divided out before the warp: unnormalised, the monocular scale drifted
  # into model.min_depth (120-step probe, five frames: 60 % of the pixels at the limit, val
  # AbsRel 0.2538 -> 0.2437); normalised, none at the limit (see data/synthetic_bench.yaml)
  normalize_depth: true
  # each training pair's motion refined by direct alignment and taught to the pose net
  # (loss.terms.motion_distillation): trained by the photometric loss alone, the pose net's
  # motion explained the pairs no better than no motion, even at the true depth (README)
  motion_refinement:
    _target_: endosfm3d.geometry.MotionRefinement
    levels: [3, 2, 1]
    iterations: 5
  optimizer:
    lr: 2.0e-4
  scheduler:
    step_size: 6
loss:
  terms:
    # the gauge of the depth's scale: without it the disparity drifted to the sigmoid's limit
    # (every pixel at model.min_depth by step 456 with the refinement, by 228 without it on
    # seed 1), where the depth is flat and passes no gradient
    disparity_anchor:
      _target_: endosfm3d.losses.DisparityAnchor
      weight: 0.1
callbacks:
  # scored on the held-out test sequences from the last checkpoint, whatever the val interval
  last_checkpoint:
    save_on_train_epoch_end: true
