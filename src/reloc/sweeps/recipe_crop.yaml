# Recipe search, second round (PoseNet RGB, CPU default backbone and budget): the crop window against the
# image (a square 112 crop of 149x112 frames, or a 96x128 crop that keeps 86% of each side, so a random
# window moves the view by a few degrees only) and the learning rate. Chosen on the validation sequence.
#   python -m reloc.train -m --config-name recipe_crop
defaults:
  - train
  - override model: posenet_rgb
  - override scheduler: cosine
  - _self_

data:
  short_side: 112

sweep:
  name: recipe_crop

hydra:
  sweeper:
    params:
      crop: 112,[96,128]
      optimizer.lr: 5e-4,1e-3
