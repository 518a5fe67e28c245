# @package _global_
# Paper ablation row 4: DoRA, MHA-ResNet pose, fixed K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: dora
  - override /model/pose: mha_resnet
  - override /model/intrinsics: fixed
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
