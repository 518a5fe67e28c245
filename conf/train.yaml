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
# "last" resumes from the newest checkpoint of this run's folder; "auto" does if there is
# one (else starts); or a path
ckpt_path: null
# leave a run folder that already holds a finished run's metrics.json as it is (a re-launched
# sweep then trains only what is missing; with ckpt_path=auto it resumes the unfinished ones)
skip_finished: false
# validate once before training so the log holds an untrained baseline
validate_before_training: true
test_after_training: false
