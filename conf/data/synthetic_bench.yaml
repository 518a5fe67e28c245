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
# +-1 gives the untrained nets a warp that beats the identity (with (0, -3, 3) alone the
# automask left depth without gradient: fixed-K AbsRel stayed at the untrained 0.2538 for 816
# steps); +-3 carries more of the rotation that identifies f. 120-step probes from random
# weights: (0, -1, 1) 0.2524 -> 0.2142, these five 0.2538 -> 0.2300, (0, -3, 3) unchanged
frame_ids: [0, -3, -1, 1, 3]
cameras: per_sequence
seed: 0
augment: false
batch_size: 4
