# @package _global_
# The synthetic self-calibration benchmark (bash experiments/synthetic_bench.sh): ResNet-18
# depth and pose, no flow nets, Monodepth2 loss, frames (0, -1, +1), depth normalised by its
# mean inverse depth, motion refined by direct alignment in training, the disparity's mean
# anchored, 4 epochs of 228 steps at 128x160 (the learning rate a tenth after 2). Its rows are
# the intrinsics axis:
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
  # 4 epochs, not 8: with the rate a tenth every 2 epochs, later epochs would train at 2e-6
  # and below; the depth measured at step 912 (README, "The far lumen") is what is scored
  max_epochs: 4
  check_val_every_n_epoch: 2
model:
  # each depth map's scale held at 1 before the warp: unnormalised, the monocular scale drifted
  # into model.min_depth (120-step probe, five frames: 60 % of the pixels at the limit, val
  # AbsRel 0.2538 -> 0.2437). Held by its mean inverse depth, not its mean depth: the mean
  # follows the colon's far, dark lumen, which drifted hundreds of times farther than the
  # walls and shrank every other pixel with it (seed 0, val AbsRel at steps 228 / 456 / 912:
  # mean depth 0.1120 / 0.1397 / 0.2407; mean disparity 0.1778 / 0.0974 / 0.1178, and on
  # seed 1 0.1131 / 0.0811 / 0.1227; README)
  normalize_depth: disparity
  # each training pair's motion refined by direct alignment and taught to the pose net
  # (loss.terms.motion_distillation): trained by the photometric loss alone, the pose net's
  # motion explained the pairs no better than no motion, even at the true depth (README)
  motion_refinement:
    _target_: endosfm3d.geometry.MotionRefinement
    levels: [3, 2, 1]
    iterations: 5
  # from step 456 (2 of the 4 epochs) each refined translation is lengthened or shortened to
  # the length that minimises its pair's photometric error: the refinement's own length, held
  # fixed in the step, kept adding contrast to the depth past the truth (the colon's lumen rim
  # too far). Val AbsRel at steps 684 / 912, seeds 0 / 1: 0.0823 / 0.0858 and 0.0855 / 0.0809,
  # against 0.0935 / 0.1045 and 0.1026 / 0.0972 without it. From step 0 the depth stayed flat
  # (0.2551 at step 228, seed 0): the mismatch is also what first gives the depth its contrast
  # (README, "What holds the lumen's rim too far")
  fit_translation_length: true
  fit_translation_length_after: 456
  optimizer:
    lr: 2.0e-4
  scheduler:
    # a tenth every 2 epochs: the depth is best near step 456 and then still drifts, slower
    # with a smaller rate (val AbsRel at step 912, seeds 0 / 1: 0.1006 / 0.0943 against
    # 0.1178 / 0.1227 at a constant 2e-4; README)
    step_size: 2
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
