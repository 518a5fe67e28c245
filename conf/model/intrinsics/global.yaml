# @package model
# One learnable pinhole camera for every frame (endosfm3d.models.camera.PinholeCamera): log
# focal with square pixels, principal point at the image centre, its own Adam group at lr 1e-3
intrinsics: global
camera:
  _target_: endosfm3d.models.camera.PinholeCamera
  # f / W at the start: a field-of-view prior, 1 / (2 tan(hfov / 2)); 0.8 = 64 degrees
  initial_focal: 0.8
  num_cameras: 1
  learn_aspect: false
  learn_principal_point: false
  lr: 1.0e-3
  freeze_steps: 0
# image-unit motion is the plain motion at the camera's initial focal
pose:
  reference_focal: ${model.camera.initial_focal}
