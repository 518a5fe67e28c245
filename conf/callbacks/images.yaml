images:
  _target_: endosfm3d.callbacks.images.ImageLogger
  every_n_steps: 500
  max_samples: 2
  max_snippets: 32
  dirpath: ${paths.output_dir}/images
  log_validation: true
