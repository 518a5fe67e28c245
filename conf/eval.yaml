# python -m endosfm3d.eval ckpt_path=CKPT [data=NAME data.root=...]
defaults:
  # endosfm3d.eval: lets ext_poses.NAME=FILE add a key without Hydra's +
  - eval_schema
  - data: null
  - paths: default
  - hydra: default
  - _self_

task_name: eval
ckpt_path: null
device: auto
# score another method's saved predictions under the same protocol
ext_depth: null
# depth | disp
ext_depth_kind: depth
# NAME: FILE per test trajectory, e.g. ext_poses.sequence1=poses_sq1.npy
ext_poses: {}

# the GT depth range is the data config's (data.min_depth, data.max_depth)
eval:
  alignment: median
  crop: null
  snippet_length: 5
  rescale_focal: false
  batch_size: 4
  # test-time calibration of a learnable camera (model.intrinsics=global) on every test
  # trajectory, networks frozen: where f / W starts ("learned": the mean of the training
  # cameras, the model's prior for an unseen camera; "prior": the training's initial focal;
  # or a number)
  calibration:
    initial_focal: learned
    # "tracks" (endosfm3d.track_calibration.calibrate_from_tracks: a bundle adjustment over
    # feature tracks from the depth network's depth; of the options below only zoom_knots,
    # fit_principal_point and fit_aspect apply, and zoom_knots=0 fits one focal without
    # reading a zoom head; a video with too little texture falls back to the frame pairs) or
    # "photometric" (calibrate_video: the frame pairs, the options below). The tracks met every
    # focal target of the synthetic benchmark, the frame pairs only the rotating colon's
    # (endosfm3d.calibration.DEFAULT_CALIBRATION_METHOD; README, "The aspect")
    method: tracks
    # with method=tracks: also fit the principal point (one per video, from the image centre)
    fit_principal_point: false
    # with method=tracks: also fit the aspect fy / fx (one per video, from square pixels);
    # false holds square pixels (README, "The aspect")
    fit_aspect: true
    # a zooming video's per-frame focal: 0 takes the zoom head's relative zoom as it is; K >= 2
    # also fits a correction of that profile, piecewise linear between K knots
    # (endosfm3d.calibration.calibrate_video)
    zoom_knots: 0
    # also fit one contrast exponent of the depth about its median, for a depth net whose
    # depth is compressed or exaggerated (calibrate_video(fit_depth_contrast=); README)
    fit_depth_contrast: false
    # the frame gaps of the fitted pairs (null: the model's frame_ids), and whether a pair
    # wider than one frame starts from the product of the consecutive pairs' motions instead
    # of the pose net's own, trained on consecutive frames (README, "Gap 3 from chained motion")
    gaps: null
    compose_motion: false
    # leave out of the fit, per frame pair, this fraction of its pixels: those that no focal
    # of the profile search explains (calibrate_video(unexplained_fraction=); README, "Pixels
    # no focal explains", measured there; endosfm3d.calibration.TEST_TIME_UNEXPLAINED_FRACTION).
    # 0 keeps every pixel, as the README's tables before that section were scored
    unexplained_fraction: 0.3
    # refine every frame pair's motion by direct alignment before the fit
    # (calibrate_video(refinement=MOTION_REFINEMENT); README, "The zoom profile: the forward
    # motion took it")
    refine_motion: false
    # with zoom_knots, move each pair's forward translation with the zoom profile so that the
    # profile keeps the first-order flow (calibrate_video(zoom_flow_compensation=); same README
    # section)
    zoom_flow_compensation: false
    # run the fit this many times, each pass from the focal the one before ended at, so that
    # the result does not depend on initial_focal (calibrate_video(passes=); README, "A second
    # pass: the fit no longer depends on its start")
    passes: 1
  # which K turns the pose net's motion into the scored trajectory (a pose net in image units
  # needs one): "model", the model's own (the dataset's with fixed intrinsics, the head's, or
  # a learnable camera's for an unseen video: the mean of its training cameras); "calibrated",
  # the test-time calibration's above, per frame, determined by the video or not
  # (model.intrinsics=global; endosfm3d.reconstruct takes it only where determined);
  # "truth", the dataset's K, a diagnostic that separates the pose net's error from the focal
  # length's
  trajectory_intrinsics: model
