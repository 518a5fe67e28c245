# Monodepth2's objective: per-pixel minimum reprojection with automasking, disparity
# smoothness 1e-3 (the appearance-flow terms of the base apply only with a flow model)
defaults:
  - af_sfmlearner
  - _self_

terms:
  photometric:
    min_reprojection: true
    automask: true
  disparity_smoothness:
    weight: 1.0e-3
