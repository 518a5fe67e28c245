defaults:
  - af_sfmlearner
  - _self_

disparity_smoothness: 1.0e-3
min_reprojection: true
automask: true
