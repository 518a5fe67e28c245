# Distributed data parallel: one process per device (and node). data.batch_size is per
# device; sync_batchnorm needs GPUs (set it false for a CPU run).
defaults:
  - default
  - _self_

strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  # fixed K leaves the intrinsics head out of the loss
  find_unused_parameters: true
accelerator: gpu
devices: auto
num_nodes: 1
sync_batchnorm: true
