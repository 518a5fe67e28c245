# @package _global_
# Shared settings of the synthetic self-calibration benchmark rows (synthetic_bench_*.yaml):
# ResNet-18 depth, no flow nets, Monodepth2 loss, 6 epochs of 76 steps (~4.5 min on CPU)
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
  max_epochs: 6
  check_val_every_n_epoch: 3
model:
  optimizer:
    lr: 2.0e-4
callbacks:
  # scored on the held-out test sequences from the last checkpoint, whatever the val interval
  last_checkpoint:
    save_on_train_epoch_end: true
