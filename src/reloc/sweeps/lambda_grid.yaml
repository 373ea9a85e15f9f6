# The orientation weights λ (loss.<stream>.beta) of the two streams on a grid (Hydra's basic sweeper):
# the paper's 250 (colour) / 300 (depth), and 1/5 and 5 times them, 3 x 3 = 9 jobs.
#   python -m reloc.train -m --config-name lambda_grid [+stage=separate] [experiment=smoke]
defaults:
  - train
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: lambda_grid

hydra:
  sweeper:
    params:
      loss.color.beta: 50,250,1250
      loss.depth.beta: 60,300,1500
