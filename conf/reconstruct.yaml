# python -m endosfm3d.reconstruct input=PATH ckpt_path=CKPT out=DIR [key=value ...]
defaults:
  - override hydra/job_logging: stdout
  - _self_

# video file or folder of frames
input: ???
ckpt_path: ???
out: ???
overwrite: false
# frame selection: every stride-th frame in [start, end); ints are frames, "12.5s" seconds
stride: 1
start: null
end: null
# frame rate of a folder of frames (videos carry their own), for times in seconds
fps: null
batch_size: 8
# [fx, fy, cx, cy] in pixels of the input video; null: the model's prediction or a guess
K: null
# auto (detected endoscope disc) | none | path to a mask image (white = tissue)
mask: auto
mask_threshold: 0.08
# depth range kept (depth-network units, mm)
min_depth: 0.1
max_depth: 150.0
# multi-view consistency: relative depth tolerance and neighbours that must agree (0 = off)
consistency_tol: 0.05
consistency_views: 1
# point-cloud voxel (depth units); null: 0.5 % of the median depth
voxel_size: null
max_points: 1000000
outlier_neighbours: 16
# statistical outlier removal threshold in standard deviations; null disables
outlier_std: 2.0
# skip-one consistency check of the relative poses (flags and averages outliers)
trajectory_refine: false
rot_tol_deg: 2.0
trans_tol: 0.5
# test-time refinement of pose, intrinsics and depth adapters (0 = off)
refine_steps: 0
refine_lr: 1.0e-4
refine_batch_size: 4
refine_pool: 64
# TSDF mesh via Open3D (pip install 'endosfm3d[mesh]')
mesh: false
# null: twice the point-cloud voxel
mesh_voxel_size: null
preview_frames: 6
binary_ply: true
# auto | cpu | cuda
device: auto
seed: 0
progress: true

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
