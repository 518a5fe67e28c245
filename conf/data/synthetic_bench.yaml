# The synthetic self-calibration benchmark's data (python -m endosfm3d.train
# +experiment=synthetic_bench). Sequence i shows scene scenes[i % 3] under camera motion
# motions[i % 3] with intrinsics[i % 6]: a colon (mostly forward motion, 1-3 degrees of rotation
# per frame), an abdominal surface (lateral motion over a nearly planar surface) and a
# high-rotation colon control (3-5 degrees of pitch and yaw per frame), each with a fixed K
# and with a zooming K. Every split holds every combination (24 training sequences: 4 each), the
# test split is rendered from seeds no training sequence uses, and each training video is its
# own camera (data.cameras=per_sequence): its focal length must be found from that video.
defaults:
  - synthetic
  - _self_

scenes: [colon, abdomen, colon]
motions: [default, default, rotating]
intrinsics: [fixed, fixed, fixed, zoom, zoom, zoom]
num_train_sequences: 24
num_val_sequences: 6
num_test_sequences: 12
frames_per_sequence: 40
height: 128
width: 160
# both break brightness constancy (vignetting is fixed in the image, not on the tissue), which
# the photometric loss needs to see the focal length
specular: false
vignetting: false
# anti-aliased frames: one ray per pixel aliases the texture's fine detail
supersampling: 3
# frames +-1. Measured in fixed-K probes from random weights (val AbsRel at steps 0 / ~120 /
# ~400): (0, -3, 3) stayed at the untrained 0.2538 (the automask left depth without gradient);
# (0, -3, -1, 1, 3) drifted into model.min_depth unnormalised (60 % of pixels at the limit,
# 0.2538 -> 0.2437 at 120) and, with model.normalize_depth, learned first and then diverged
# (0.2538 -> 0.2122 -> 0.4790: the depth's 1-99 % range grew to 16-24x where the truth's is
# 1.2-7.6x); (0, -1, 1) normalised: 0.2523 -> 0.1839 (step 227) -> 0.1810 (456), the best, but
# it also comes apart later: 0.3357 (911). The README's benchmark section has the whole table.
frame_ids: [0, -1, 1]
cameras: per_sequence
seed: 0
augment: false
batch_size: 4
