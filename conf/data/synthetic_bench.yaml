# The synthetic self-calibration benchmark's data: a fixed set of rendered sequences (data seed
# 0 for every training seed); sequence i shows scenes[i % 2] with intrinsics[i % 4], so every
# split holds colon and abdomen sequences with a fixed K and with a zooming K, and the test
# split is rendered from seeds no training sequence uses.
defaults:
  - synthetic
  - _self_

scenes: [colon, abdomen]
intrinsics: [fixed, fixed, zoom, zoom]
num_train_sequences: 8
num_val_sequences: 4
num_test_sequences: 4
frames_per_sequence: 40
height: 64
width: 80
# both break brightness constancy (vignetting is fixed in the image, not on the tissue), which
# the photometric loss needs to see the focal length
specular: false
vignetting: false
seed: 0
augment: false
batch_size: 4
