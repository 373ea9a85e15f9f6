# Table II: PoseNet on RGB, on RGB + single depth (4 channels), on RGB + MND (6 channels), and the dual-stream
# network (all three stages; its stage-two result is in each job's finetune_fc/metrics.json). 4 jobs.
#   python -m reloc.train -m --config-name models [experiment=smoke]
defaults:
  - train
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: models

hydra:
  sweeper:
    params:
      model: posenet_rgb,posenet_rgbd_single,posenet_rgb_mnd,dual_stream
