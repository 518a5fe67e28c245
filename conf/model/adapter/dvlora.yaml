_target_: endosfm3d.models.adapters.DVLoraAdapter
rank: 4
alpha: 4
dropout: 0.0
target_modules: [fc1, fc2]
residual_blocks: [2, 5, 8, 11]
train_neck: false
train_head: true
