_target_: endosfm3d.models.depth.depth_anything.DepthAnythingDepthNet
encoder: vitb
weights: null
imagenet_norm: false
official_pos_embed: true
