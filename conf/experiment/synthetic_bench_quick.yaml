# @package _global_
# The benchmark's quick variant (QUICK=1 bash experiments/synthetic_bench.sh): 64x80, 12
# training videos, one anti-aliasing sample, 4 epochs; minutes instead of hours, and too little
# resolution and training for the focal length (see the README's benchmark section).
defaults:
  - synthetic_bench
  - _self_

data:
  height: 64
  width: 80
  supersampling: 1
  num_train_sequences: 12
  num_val_sequences: 6
  num_test_sequences: 6
trainer:
  max_epochs: 4
  check_val_every_n_epoch: 4
model:
  # the benchmark's translation-length fit from the same point, 2 of the 4 epochs: 114 steps
  # an epoch here (12 videos), 228 there
  fit_translation_length_after: 228
