_target_: endosfm3d.models.adapters.VectorLoraAdapter
ranks: [14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8]
target_modules: [q_proj, v_proj]
train_neck: true
train_head: true
