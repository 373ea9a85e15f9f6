# @package _global_
# The paper's full setting (Li et al., sections IV-V), for a GPU:
#   python -m reloc.train experiment=paper [data=sevenscenes data.root=/data/7scenes/chess]
# 224 crops of 256-short-side images, the paper's SGD solver and iteration counts, λ = 250 / 300.
# The paper started from pretrained weights (Places365 GoogLeNet); set model.pretrained to a local
# state-dict file, or to imagenet when torchvision's GoogLeNet weights are in the torch hub cache.
defaults:
  - override /optimizer: sgd
  - override /scheduler: step
  - override /trainer: gpu
name: paper
crop: 224
augment: null        # the paper's augmentation is the random crop alone
depth_augment: null
occlude: null
crop_pose: false     # every crop of a frame has the frame's pose, as in the paper
baseline: null
data:
  short_side: 256
  batch_size: 32
  eval_batch_size: 128
  num_workers: 4
  val_blocks: null    # the paper trains on every training frame (and keeps stage three: nothing is chosen)
model:
  backbone: googlenet
  pretrained: imagenet
  fusion_init: random # the paper trains the fusion layers from their own initialisation
loss:                 # the paper's λ (Second Floor values)
  color: {beta: 250.0}
  depth: {beta: 300.0}
  fused: {beta: 250.0}
optimizer:
  lr: 1.0e-5          # the paper's base learning rate (with pretrained weights)
scheduler:
  step_size: 10750    # 80 epochs of the paper's ~4300 training frames at batch 32
  gamma: 0.94
stages:
  separate: {max_steps: 30000, val_every: 2000}
  finetune_fc: {max_steps: 15000, val_every: 2500, feature_crops: 16, feature_batch_size: 256}
  finetune_all: {max_steps: 20000, val_every: 2000, lr_scale: 0.8, keep_better_start: false}  # the paper keeps stage three
  single: {max_steps: 30000, val_every: 2000}
