# @package _global_
# Checks an install end to end in well under a minute on a CPU: all three stages with a tiny network
# on tiny images. Runs on a small rendered benchmark, or on any 7-Scenes-layout folder: data.root=...
name: smoke
baseline: null               # no PoseNet baseline after the dual-stream stages (train one with model=posenet_rgb)
crop: 48
model:
  backbone: tiny
  pretrained: null
  fusion_dim: 512
  feat_dim: 256              # the streams' feature sizes: their concatenation (512) fits the fusion layer,
  aux_fc_dim: 256            # so fusion_init=color can start it as the colour stream's regressor
data:
  short_side: 56
  batch_size: 8
  eval_batch_size: 32
  val_blocks: null           # 7-Scenes-layout test scenes are shorter than one block: validation on the test split
  synth:                     # a small benchmark when rendering (ignored with data.root=...)
    width: 160
    height: 120
    fx: 146.25
    fy: 146.25
    cx: 80.0
    cy: 60.0
    frames_per_sequence: 40
    val_frames: 16
    test_frames: 16
stages:
  separate: {max_steps: 16, val_every: 8}
  finetune_fc: {max_steps: 24, val_every: 12, feature_crops: 2, feature_batch_size: 32}
  finetune_all: {max_steps: 8, val_every: 8}
  single: {max_steps: 16, val_every: 8}
trainer:
  log_every_n_steps: 4
