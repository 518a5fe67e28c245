_target_: endosfm3d.models.pose.PoseIntrinsicsNet
num_layers: 18
weights: null
attention_after: []
motion_scale: 0.01
# f / W of the intrinsics head's first prediction (fx = 0.8 W, fy = 0.8 H)
initial_focal: 0.8
# predict pitch, yaw and lateral translation in image units, divided by the current focal
# (removes the first-order coupling of f and motion; see PoseIntrinsicsNet)
motion_in_image_units: false
# f / W at which image-unit motion equals plain motion
reference_focal: 0.8
# relative-zoom head for zooming endoscopes
predict_zoom: false
