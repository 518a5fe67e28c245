# @package _global_
# The README's main job: about 9 minutes on 2 CPU cores on the built-in synthetic data, AbsRel
# before/after.
# Every epoch trains on 4 sequences rendered for it (data.fresh_train_sequences: 48 distinct
# training videos over the run, validation on 2 fixed ones); with the 4 sequences of the fixed
# split repeated instead, validation AbsRel rose after the first third of the run. The lr drops
# 10x after epoch 6 (without the drop: 0.1498 -> 0.1458 -> 0.1386, with it 0.1498 -> 0.1375 ->
# 0.1283 at epochs 4, 8, 12, one thread each).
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
  fresh_train_sequences: true
trainer:
  accelerator: cpu
  max_epochs: 12
  check_val_every_n_epoch: 4
  # fresh_train_sequences: the training loader is built anew for every epoch's sequences
  reload_dataloaders_every_n_epochs: 1
model:
  optimizer:
    lr: 2.0e-4
  scheduler:
    step_size: 6
