_target_: endosfm3d.models.depth.resnet_depth.ResnetDepthNet
num_layers: 18
weights: null
num_scales: 4
