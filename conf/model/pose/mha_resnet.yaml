_target_: endosfm3d.models.pose.PoseIntrinsicsNet
num_layers: 18
weights: null
attention_after: [1, 2, 3, 4]
num_heads: 8
kv_stride: 1
motion_scale: 0.01
