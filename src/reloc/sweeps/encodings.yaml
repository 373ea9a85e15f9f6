# Table I: PoseNet on each depth encoding alone (single, triple, normalized, colorized (jet), MND). 5 jobs.
# The table's RGB row is the posenet_rgb job of the `models` sweep (or python -m reloc.train model=posenet_rgb).
#   python -m reloc.train -m --config-name encodings [experiment=smoke]
defaults:
  - train
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: encodings

hydra:
  sweeper:
    params:
      model: posenet_depth
      encoding: single,triple,normals,jet,mnd
