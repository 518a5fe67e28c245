# @package _global_
# EndoSfM3D, the paper's full method: DoRA, MHA-ResNet pose, predicted K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: dora
  - override /model/pose: mha_resnet
  - override /model/intrinsics: predicted
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
