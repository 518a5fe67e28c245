# @package _global_
defaults:
  - synthetic_bench
  - override /model/pose: mha_resnet
  - override /model/intrinsics: fixed
