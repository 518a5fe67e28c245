_target_: endosfm3d.models.flow.AppearanceFlow
position:
  _target_: endosfm3d.models.flow.PositionNet
  num_layers: 18
  weights: null
  num_scales: 4
transform:
  _target_: endosfm3d.models.flow.TransformNet
  num_layers: 18
  weights: null
  num_scales: 4
occlusion_threshold: 0.95
