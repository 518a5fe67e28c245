# The arguments every SfMDataModule takes (endosfm3d.data.base), pulled into each data config
# by its defaults list; a data config lists only what differs from these.
height: 256
width: 320
frame_ids: [0, -1, 1]
num_scales: 4
augment: true
batch_size: 12
num_workers: 4
eval_batch_size: null
