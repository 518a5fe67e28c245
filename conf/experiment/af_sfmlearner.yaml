# @package _global_
# AF-SfMLearner: ResNet-18 depth and pose with the optical- and appearance-flow nets, fixed K
defaults:
  - override /model/depth: resnet18
  - override /model/adapter: none
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
