# @package _global_
# The README's main job: about 3.5 minutes on 2 CPU cores on the built-in synthetic data,
# AbsRel before/after.
# Every epoch trains on 4 sequences rendered for it (data.fresh_train_sequences: 32 distinct
# training videos over the run, validation on 2 fixed ones); with the 4 sequences of the fixed
# split repeated instead, validation AbsRel rose after the first third of the run. The lr drops
# 10x after epoch 6. 8 epochs, not 12: with two threads the run's validation AbsRel was
# 0.1459 / 0.1198 / 0.1242 at epochs 4 / 8 / 12 (a1 0.808 / 0.855 / 0.838), so training on
# after epoch 8 cost time and made it no better (one thread: 0.1312 / 0.1268 / 0.1219).
# Tried with smoothness 1e-3 and 12 epochs, one thread, AbsRel at the end: model.min_depth=0.03
# 0.1714 and 0.01 (lr 4e-4) 0.1802, both slower to learn than 0.1 (0.1283); 64x80 0.1669 (20 %
# of its pixels at the depth limit); earlier: frames +-2, lr 5e-4 (collapsed to flat depth),
# lr 1e-4, colour/flip augmentation, batch 4, no specular/vignetting: all worse.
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
  max_epochs: 8
  check_val_every_n_epoch: 4
  # fresh_train_sequences: the training loader is built anew for every epoch's sequences
  reload_dataloaders_every_n_epochs: 1
model:
  optimizer:
    lr: 2.0e-4
  scheduler:
    step_size: 6
loss:
  terms:
    # 10x Monodepth2's 1e-3. Validation AbsRel at epochs 4 / 8 / 12, one thread: 1e-3
    # 0.1498 / 0.1375 / 0.1283 (the predicted depth drifted into model.min_depth, 20 % of the
    # 64x80 variant's pixels at the limit); 5e-3 0.1317 / 0.1296 / 0.1240; 1e-2 0.1312 /
    # 0.1268 / 0.1219; 1.5e-2 0.1821 / 0.1283 / 0.1338; 3e-2 0.1326 / 0.1686 / 0.1655; 1e-1
    # flat depth (0.2081, every pixel at the limit)
    disparity_smoothness:
      weight: 1.0e-2
