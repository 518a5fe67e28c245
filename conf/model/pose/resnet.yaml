_target_: endosfm3d.models.pose.PoseIntrinsicsNet
num_layers: 18
weights: null
attention_after: []
motion_scale: 0.01
