defaults:
  - shared/datamodule@_here_
  - _self_

_target_: endosfm3d.data.folder.FolderDataModule
path: ???
num_workers: 2
test_frame_ids: [0]
intrinsics: null
intrinsics_normalized: false
cache_size: 8
