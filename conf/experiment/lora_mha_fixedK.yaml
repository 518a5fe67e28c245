# @package _global_
# Paper ablation row 3: LoRA, MHA-ResNet pose, fixed K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: lora
  - override /model/pose: mha_resnet
  - override /model/intrinsics: fixed
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
