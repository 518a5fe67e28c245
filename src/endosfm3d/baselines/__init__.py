"""Classical baselines run on the same data as the learned models.

:mod:`.colmap`: COLMAP's self-calibration (SIFT, matching, incremental mapping with focal
refinement) through pycolmap, the optional extra ``pip install -e ".[colmap]"``.
"""
