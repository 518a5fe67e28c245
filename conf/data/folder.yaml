_target_: endosfm3d.data.folder.FolderDataModule
path: ???
height: 256
width: 320
frame_ids: [0, -1, 1]
num_scales: 4
batch_size: 12
num_workers: 2
test_frame_ids: [0]
intrinsics: null
intrinsics_normalized: false
cache_size: 8
augment: true
