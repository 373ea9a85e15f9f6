# Where the dual-stream network concatenates its streams (the paper's section V-B): after the final
# features (the paper's choice), after Icp-3 (regression 1) or after Icp-6 (regression 2). 3 jobs.
#   python -m reloc.train -m --config-name fusion [experiment=smoke]
defaults:
  - train
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: fusion

hydra:
  sweeper:
    params:
      model.fusion: final,regression1,regression2
