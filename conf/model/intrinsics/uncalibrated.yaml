# @package model
# The self-calibration shipped for uncalibrated video: one camera per video, learned not by
# gradient descent but in calibration rounds (endosfm3d.callbacks.calibration): the nets train
# with the cameras held, and every few epochs each camera is re-fitted on its own video with
# the nets frozen and every frame pair's motion re-fitted. The pose net predicts motion in image
# units and the relative zoom between frames.
defaults:
  - global
  - _self_

camera:
  # not by gradient: only the calibration rounds change it
  lr: null
pose:
  predict_zoom: true
calibration:
  _target_: endosfm3d.callbacks.calibration.CameraCalibration
  # the first round after 40 % of the epochs, then one every 2 epochs
  start: 0.4
  every_n_epochs: 2
