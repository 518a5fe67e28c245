# @package _global_
defaults:
  - synthetic_bench
  - override /model/pose: resnet
  - override /model/intrinsics: fixed
