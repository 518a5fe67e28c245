# @package _global_
# Monodepth2 baseline: ResNet-18 depth and pose, min reprojection + automask, fixed K
defaults:
  - override /model/depth: resnet18
  - override /model/adapter: none
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: none
  - override /loss: monodepth2
  - override /data: scared
