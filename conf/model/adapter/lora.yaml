_target_: endosfm3d.models.adapters.LoraAdapter
rank: 14
alpha: 16
dropout: 0.1
target_modules: [q_proj, v_proj]
use_dora: false
train_neck: false
train_head: true
