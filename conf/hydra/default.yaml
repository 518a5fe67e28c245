run:
  dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multirun_${now:%Y-%m-%d_%H-%M-%S}
  # one folder per row of the sweep, named by its overrides, one subfolder per seed; the
  # leading ./ keeps the path inside the sweep folder when no override names the row
  subdir: ./${hydra.job.override_dirname}/seed=${seed}
job:
  chdir: false
  config:
    override_dirname:
      exclude_keys: [seed, ckpt_path, skip_finished, trainer.fast_dev_run, data.root, data.cache_dir,
                     paths.root_dir, paths.log_dir, paths.data_dir]
