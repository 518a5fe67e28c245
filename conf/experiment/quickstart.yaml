# @package _global_
# The README's main job: a few CPU minutes on the built-in synthetic data, AbsRel before/after
defaults:
  - override /data: synthetic
  - override /model/depth: resnet18
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: none
  - override /loss: monodepth2

task_name: quickstart
data:
  height: 96
  width: 128
  batch_size: 6
  augment: false
trainer:
  accelerator: cpu
  max_epochs: 12
  check_val_every_n_epoch: 4
model:
  optimizer:
    lr: 2.0e-4
