# python -m endosfm3d.train [+experiment=NAME] [group=option ...] [key=value ...]
defaults:
  - data: synthetic
  - model: sfm
  - loss: af_sfmlearner
  - trainer: default
  - logger: csv
  - callbacks: default
  - paths: default
  - hydra: default
  - _self_

task_name: train
seed: 0
# "last" resumes from the newest checkpoint of this run's folder; or a path
ckpt_path: null
# validate once before training so the log holds an untrained baseline
validate_before_training: true
test_after_training: false
