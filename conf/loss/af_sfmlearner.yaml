# AF-SfMLearner / EndoSfM3D objective: SSIM + L1 photometric (alpha 0.85), mean over sources,
# no automask; disparity smoothness 1e-4, transform constraint (L_ax) 0.01, transform
# smoothness (L_rs) 0.01, position smoothness 1e-3 (AF-SfMLearner's published weights).
# The transform and position terms apply only with a flow model (model/flow=af), the motion
# distillation only with model.motion_refinement.
_target_: endosfm3d.losses.Objective
ssim_alpha: 0.85
recompute_photometric: true
terms:
  photometric:
    _target_: endosfm3d.losses.PhotometricReprojection
    weight: 1.0
    min_reprojection: false
    automask: false
    mask_out_of_view: false
  disparity_smoothness:
    _target_: endosfm3d.losses.DisparitySmoothness
    weight: 1.0e-4
  transform_constraint:
    _target_: endosfm3d.losses.TransformConstraint
    weight: 0.01
  transform_smoothness:
    _target_: endosfm3d.losses.TransformSmoothness
    weight: 0.01
  registration:
    _target_: endosfm3d.losses.Registration
    weight: 1.0
  position_smoothness:
    _target_: endosfm3d.losses.PositionSmoothness
    weight: 1.0e-3
  # the pose net against its motion refined by direct alignment (only with
  # model.motion_refinement)
  motion_distillation:
    _target_: endosfm3d.losses.MotionDistillation
    weight: 1.0
