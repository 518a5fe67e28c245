# python -m endosfm3d.eval ckpt_path=CKPT [data=NAME data.root=...]
defaults:
  - data: null
  - paths: default
  - hydra: default
  - _self_

task_name: eval
ckpt_path: null
device: auto
# score another method's saved predictions under the same protocol
ext_depth: null
ext_depth_kind: depth
ext_poses: {}

eval:
  alignment: median
  min_depth: 1.0e-3
  max_depth: 150.0
  crop: null
  snippet_length: 5
  rescale_focal: false
  batch_size: 4
