depth_metrics:
  _target_: endosfm3d.callbacks.metrics.DepthMetricsCallback
  alignment: median
  min_depth: 1.0e-3
  max_depth: 150.0
intrinsics_metrics:
  _target_: endosfm3d.callbacks.metrics.IntrinsicsMetricsCallback
pose_metrics:
  _target_: endosfm3d.callbacks.metrics.SnippetPoseCallback
