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
frame_ids: [0, -1, 1]
num_scales: 4
augment: true
batch_size: 8
num_workers: 0
eval_batch_size: null
cache_dir: null
