defaults:
  - metrics
  - images
  - _self_

model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best-{epoch:03d}"
  monitor: val/abs_rel
  mode: min
  save_top_k: 1
  auto_insert_metric_name: false
# written at every epoch end (Lightning 2.6 refreshes save_last only when a new best is saved)
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  save_top_k: 1
  enable_version_counter: false
# the rich bar on a terminal, plain lines every every_n_steps batches in a log file; nothing
# with trainer.enable_progress_bar=false (endosfm3d.callbacks.progress)
progress_bar:
  _target_: endosfm3d.callbacks.progress.progress_bar
  enabled: ${oc.select:trainer.enable_progress_bar,true}
  every_n_steps: 50
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
