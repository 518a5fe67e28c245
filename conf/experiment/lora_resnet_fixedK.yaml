# @package _global_
# Paper ablation row 1: LoRA, ResNet pose, fixed K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: lora
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
