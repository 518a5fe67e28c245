defaults:
  - shared/datamodule@_here_
  - _self_

_target_: endosfm3d.data.c3vd.C3VDDataModule
root: ${paths.data_dir}/C3VD
train_split: train.txt
val_split: null
test_split: test.txt
val_fraction: 0.1
test_frame_ids: [0]
camera: undistort
undistort_focal: null
undistort_size: null
crop: null
depth_gt_splits: [val, test]
# C3VD's depth TIFFs encode 0 to 100 mm (value / 65535 * 100, 65535 = invalid)
max_depth: 100.0
test_depth_native: true
