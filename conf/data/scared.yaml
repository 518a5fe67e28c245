defaults:
  - shared/datamodule@_here_
  - _self_

_target_: endosfm3d.data.scared.ScaredDataModule
root: ${paths.data_dir}/SCARED
layout: afsfm
image_ext: .png
train_split: train_files.txt
val_split: val_files.txt
test_split: test_files.txt
test_frame_ids: [0]
depth_gt_splits: [test]
pose_gt_splits: []
gt_depths: null
test_depth_native: true
