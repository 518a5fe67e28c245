# offline unless WANDB_MODE / `wandb login` say otherwise; never needs the network
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: endosfm3d
  name: ${task_name}
  offline: ${oc.decode:${oc.env:WANDB_OFFLINE,true}}
