# @package _global_
# DARES: DA2-S with Vector-LoRA on q,v of every block, AF-SfMLearner losses, fixed K
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: vector_lora
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
