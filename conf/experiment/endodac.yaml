# @package _global_
# EndoDAC: DA2-S with DV-LoRA, predicted intrinsics, AF-SfMLearner losses
defaults:
  - override /model/depth: da2_vits
  - override /model/adapter: dvlora
  - override /model/pose: resnet
  - override /model/intrinsics: predicted
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared
