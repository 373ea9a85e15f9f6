# Recipe search on the colour network alone (PoseNet RGB at the CPU default's backbone and budget): the
# paper's λ (loss.color.beta) against a smaller one, and the learning rate, with the warm-up + cosine
# schedule. Chosen on the validation sequence (the objective); the test conditions are reported, not searched.
#   python -m reloc.train -m --config-name recipe_rgb
defaults:
  - train
  - override model: posenet_rgb
  - override scheduler: cosine
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: recipe_rgb

hydra:
  sweeper:
    params:
      loss.color.beta: 25,250
      optimizer.lr: 1e-4,5e-4
