# python -m endosfm3d.reconstruct input=PATH ckpt_path=CKPT out=DIR [key=value ...]
# The keys and their defaults are the schema reconstruct_schema (endosfm3d.reconstruct):
# input, ckpt_path, out, fps, and every field of endosfm3d.recon.ReconstructOptions, which
# documents each one; an unknown key is an error. Show them all with --cfg job.
defaults:
  - reconstruct_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
