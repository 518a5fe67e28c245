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
# camera motion per sequence (cycled): default | rotating | forward
motions: default
specular: true
vignetting: true
# rays per pixel side (odd): 3 renders anti-aliased frames, 9x the render time
supersampling: 1
seed: 0
batch_size: 8
num_workers: 0
cache_dir: null
# shared: one camera films every sequence; per_sequence: each training video its own camera
cameras: shared
# true: every epoch trains on num_train_sequences new sequences (epoch e: training seeds
# e * num_train_sequences ...), rendered as the epoch starts; validation and test stay fixed.
# Needs trainer.reload_dataloaders_every_n_epochs=1 and cameras=shared
fresh_train_sequences: false
