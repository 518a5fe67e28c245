# AF-SfMLearner / EndoSfM3D weights (REFERENCE.md section 6)
ssim_alpha: 0.85
disparity_smoothness: 1.0e-4
min_reprojection: false
automask: false
transform_constraint: 0.01
transform_smoothness: 0.01
position_smoothness: 1.0e-3
