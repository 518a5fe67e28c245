defaults:
  - depth: resnet18
  - adapter: none
  - pose: resnet
  - intrinsics: fixed
  - flow: none
  - _self_

_target_: endosfm3d.lit_module.SfMLitModule
objective: ${loss}
frame_ids: ${data.frame_ids}
# the network's depth range (disp_to_depth); the ground truth's is data.min_depth / max_depth
min_depth: 0.1
max_depth: 150.0
# hold each predicted depth map's scale at 1 before the warp and everything downstream, so
# the loss does not push the monocular scale into min_depth / max_depth: true (or depth)
# divides it by its mean depth, disparity multiplies it by its mean inverse depth, which a few
# far pixels do not move (each frame is then in units of its own scale: see SfMLitModule for
# what that costs a fused reconstruction)
normalize_depth: false
# with normalize_depth: the scale a constant in the backward pass (the same forward), so that a
# pixel's gradient does not carry how it moves every other pixel through the scale
detach_depth_scale: false
# warp and compare each scale at its own resolution (an image pyramid, SfMLearner's and
# Monodepth's loss) instead of every scale at full resolution (Monodepth2's): the coarse levels
# widen the pose's basin when frames move by several pixels over fine texture
photometric_pyramid: false
# refine each pair's motion by direct alignment in training and teach it to the pose net
# (loss.terms.motion_distillation); e.g. {_target_: endosfm3d.geometry.MotionRefinement}
motion_refinement: null
# with motion_refinement: each refined translation then brought to the length that minimises
# the pair's photometric error, so the depth's scale has no gradient to pass on (README)
fit_translation_length: false
# the training step from which it applies (from random weights it kept the depth flat)
fit_translation_length_after: 0
# a diagnostic for the synthetic data: warp every training pair with its true motion (in the
# predicted depth's unit) instead of the pose net's or the refinement's
ground_truth_motion: false
alternating: true
channels_last: true
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4
  fused: true
scheduler:
  _target_: torch.optim.lr_scheduler.StepLR
  _partial_: true
  step_size: 10
  gamma: 0.1
