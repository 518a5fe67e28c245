# @package model
# One learnable pinhole camera per video (endosfm3d.models.camera.PinholeCamera), learned by
# gradient descent jointly with the nets: log focal with square pixels, principal point at the
# image centre, its own Adam group at lr 1e-3. The pose net predicts motion in image units.
intrinsics: global
camera:
  _target_: endosfm3d.models.camera.PinholeCamera
  # f / W at the start: a field-of-view prior, 1 / (2 tan(hfov / 2)); 0.8 = 64 degrees
  initial_focal: 0.8
  # one per training video with data.cameras=per_sequence, else one
  num_cameras: ${num_cameras:${oc.select:data.cameras,shared},${oc.select:data.num_train_sequences,1}}
  learn_aspect: false
  learn_principal_point: false
  lr: 1.0e-3
  freeze_steps: 0
  # 0: the camera does not zoom; else the most frames a training video has, and each camera
  # holds a per-frame zoom that calibration rounds set (model.calibration.zoom_knots, the
  # uncalibrated row) and the training warp uses for each frame of a pair
  zoom_frames: 0
pose:
  motion_in_image_units: true
  # image-unit motion is the plain motion at the camera's initial focal
  reference_focal: ${model.camera.initial_focal}
