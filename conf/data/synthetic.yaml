defaults:
  - shared/datamodule@_here_
  - _self_

_target_: endosfm3d.data.synthetic.SyntheticDataModule
scenes: [colon, abdomen]
num_train_sequences: 4
num_val_sequences: 2
num_test_sequences: 2
frames_per_sequence: 40
height: 128
width: 160
intrinsics: fixed
specular: true
vignetting: true
seed: 0
batch_size: 8
num_workers: 0
cache_dir: null
