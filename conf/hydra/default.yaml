run:
  dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multirun_${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.override_dirname}
job:
  chdir: false
  config:
    override_dirname:
      exclude_keys: [seed, ckpt_path, trainer.fast_dev_run]
