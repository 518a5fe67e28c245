depth_metrics:
  _target_: endosfm3d.callbacks.metrics.DepthMetricsCallback
  alignment: median
  min_depth: ${data.min_depth}
  max_depth: ${data.max_depth}
intrinsics_metrics:
  _target_: endosfm3d.callbacks.metrics.IntrinsicsMetricsCallback
pose_metrics:
  _target_: endosfm3d.callbacks.metrics.SnippetPoseCallback
