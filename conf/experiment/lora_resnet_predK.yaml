# @package _global_
# Paper ablation row 2: LoRA, ResNet pose, predicted K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: lora
  - override /model/pose: resnet
  - override /model/intrinsics: predicted
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
