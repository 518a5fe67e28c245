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
# the ground truth's valid depth range (mm): validation (callbacks.depth_metrics) and eval score
# only GT pixels in (min_depth, max_depth) and clamp the aligned prediction to it. The
# community protocol's 1e-3 to 150 mm (SCARED's); a dataset with another range overrides it.
# The network's own range (disp_to_depth) is model.min_depth / model.max_depth.
min_depth: 1.0e-3
max_depth: 150.0
