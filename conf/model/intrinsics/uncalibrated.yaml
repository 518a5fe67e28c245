# @package model
# The self-calibration shipped for uncalibrated video: one camera per video, learned not by
# gradient descent but in calibration rounds (endosfm3d.callbacks.calibration): the nets train
# with the cameras held, and every few epochs each camera is re-fitted on its own video with
# the nets frozen and every frame pair's motion re-fitted. The pose net predicts motion in image
# units.
defaults:
  - global
  - _self_

camera:
  # not by gradient: only the calibration rounds change it
  lr: null
pose:
  # no relative-zoom head: it learned no zoom on the benchmark (consecutive pairs' log zoom
  # against the truth: r 0.10 on the test videos, 0.36 on the training ones; seed 0) and cost
  # the motion. Synthetic benchmark from 0.533 W, seeds 0 / 1, test snippet ATE with the head
  # 1.158 / 1.24, without it 0.994 / 1.061, fixed K 1.058 / 1.05; test AbsRel 0.0797 /
  # 0.0876, 0.0758 / 0.0812, fixed K 0.0810 / 0.0786 (README, "The relative-zoom head").
  # A zooming video's per-frame focal then comes from the test-time calibration's
  # zoom_knots
  predict_zoom: false
calibration:
  _target_: endosfm3d.callbacks.calibration.CameraCalibration
  # Early and often, so that the cameras are near the truth before the depth learns under a wrong
  # focal: the first round after a quarter of the epochs, then one every epoch; every fit whose
  # video's geometry fixes f moves its camera (at most 1.25x a round), even while its frame pairs
  # still disagree (update: determined waits for them to agree); a camera no fit moved takes the
  # median of the measured cameras (undetermined: keep leaves it). Synthetic benchmark from 0.533
  # W (0.65x), with the zoom head then, seeds 0 / 1: val AbsRel at step 912 0.0833 / 0.0865,
  # against 0.0858 / 0.0809 with the true K and 0.1486 (seed 0) with the earlier schedule (after
  # 40 %, every 2 epochs, determined, keep); the training cameras 5.9 / 7.2 % off at the end
  # against 28.6 % (README, "Self-calibration rounds: early and often"). With undetermined: keep
  # (seed 0) the 9 cameras no fit moved (8 abdomen) stayed 32.5 % off: val AbsRel 0.0861 at step
  # 912, test AbsRel 0.0819 against 0.0797 pooled
  # photometric: each video's frame pairs at the frozen nets' depth and re-fitted motion;
  # tracks: each video's feature tracks bundle adjusted, the nets' depth only starting the
  # points (endosfm3d.track_calibration; README, "Tracks in training"), which can also run
  # before the first step (before_training, every point started at one depth)
  method: photometric
  before_training: false
  # a round moves a camera by at most this factor (null: no limit, for track rounds, which do
  # not depend on how far the nets have come)
  max_change: 1.25
  start: 0.25
  every_n_epochs: 1
  update: identifiable
  undetermined: pool
  # 0: one focal per video in training; K >= 2: each round also fits every training video's
  # zoom profile (K knots) into its camera's per-frame zoom (needs model.camera.zoom_frames).
  # Off: on the benchmark (seed 1, 4 knots) the rounds' profiles were further from the truth
  # than no zoom at all (mean error 7.24, 6.29, 4.22, 2.85 % after rounds 1-4, against 2.05 %
  # flat), and even the true zoom in the warp (the fixed row) left the pose net taking the
  # test videos' zoom as forward motion (README, "Each frame's own focal in the training warp")
  zoom_knots: 0
