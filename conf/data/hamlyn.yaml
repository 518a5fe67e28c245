defaults:
  - shared/datamodule@_here_
  - _self_

_target_: endosfm3d.data.hamlyn.HamlynDataModule
root: ${paths.data_dir}/Hamlyn
test_sequences: null
train_sequences: []
val_sequences: []
test_frame_ids: [0]
image_dir: image01
depth_dir: depth01
intrinsics_file: intrinsics.txt
intrinsics: null
crop: null
test_depth_native: false
