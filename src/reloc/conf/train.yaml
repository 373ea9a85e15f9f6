# reloc training: python -m reloc.train [+stage=separate|finetune_fc|finetune_all|all|single] [overrides]
# Without +stage, a dual-stream model runs all three stages and a PoseNet model its single stage.
defaults:
  - train_schema       # the types of the keys below (reloc.common.options.TrainConfig)
  - _self_
  - data: rendered
  - encoding: mnd
  - model: dual_stream
  - loss: euclidean
  - optimizer: adam
  - scheduler: cosine
  - trainer: default
  - logger: csv
  - callbacks: default
  - refine: gicp         # refinement against a map of the training frames (reloc.refine); refine=none: off
  - paths: default
  - hydra: default
  - experiment: null

name: default        # experiment name; its stages write to ${paths.output_root}/${name}/<stage>/
seed: 0              # global seed (Python, NumPy, torch, DataLoader workers)
crop: [96, 128]      # crop (h, w) taken on the device from the cached images: 86% of a 112x149 frame's height and
                     # width, so a random window turns the view by a few degrees only (paper: 224x224 of 256-short-side)
# Position outputs standardised by the training set's per-axis mean/std (undone inside the network, so every
# output is in metres) and quaternion biases started at the mean training orientation (reloc.models.regressors)
standardize_targets: true
# Quaternion outputs standardised the same way: raw quaternion = mean + spread * FC(x), the spread the per-component
# standard deviation of the training quaternions (reloc.models.regressors). Measured (docs/results.md):
# better single-stream networks (PoseNet RGB, each stream), no gain for the fused network, so off by default
standardize_orientation: false
# A random crop off the frame's centre shows what the camera would see turned towards the crop's centre (a shift of
# dx pixels: about atan(dx/fx), up to 4 degrees at the default crop): true trains on that turned camera's pose, and
# sampled crops' predictions (bayesian.samples) are turned back before they are averaged; false: every crop of a
# frame has the frame's pose (label noise of up to the crop's turn)
crop_pose: true
# Colour-only photometric augmentation in training (Kornia, on the device, after the crop; null: off):
# exposure gain·x^gamma with probability p, saturation, sensor noise, motion blur
augment:
  p: 0.8
  gain: [0.25, 1.3]
  gamma: [0.7, 1.5]
  saturation: 0.2
  noise_std: 0.03
  noise_p: 0.5
  blur_p: 0.2
  blur_kernel: 7
# Depth-only sensor faults in training, on the metric depth before it is encoded (null: off): boxes of missing
# depth (holes) and of something near the sensor (occluders), and missing pixels, in the stages listed. Only in
# the fusion stages: the fusion layers learn when the depth stream cannot be trusted (fast motion, people in
# view), while stage one trains the depth stream on the depth as measured (faults there made it worse)
depth_augment:
  stages: [finetune_fc, finetune_all]
  hole_p: 0.5
  hole_scale: [0.02, 0.2]
  occluder_p: 0.3
  occluder_depth: [0.6, 2.0]
  dropout: 0.02
# Something passing in front of the camera in training (a person walking through the view: the dynamic condition),
# in the colour and the depth of the same pixels, in the stages listed (separate | finetune_fc | finetune_all |
# single, the PoseNet baselines): with probability p, an upright box of `scale` of the frame's area, width/height in
# `aspect`, a random textured colour, one depth in `depth` metres. Off by default (no stage): in the fusion stages
# (occlude.stages=[finetune_fc,finetune_all]) it cut dynamic orientation by 5 degrees over three seeds, but every
# other condition lost a little and the overall median 0.7 degrees; in every stage (one seed) it cost the colour
# stream 3 degrees and the final network 1.5 (docs/results.md)
occlude:
  stages: []
  p: 0.5
  scale: [0.05, 0.3]
  aspect: [0.25, 0.8]
  depth: [1.0, 2.6]
# Speed (trainer=gpu trains under bf16 autocast): the network's weights and inputs in channels-last memory format
# while a stage trains (auto: on a CUDA device and on the CPU, where it makes the default's steps a quarter faster;
# the test evaluation at a stage's end runs in the default layout, as reloc.evaluate does), and torch.compile of
# the network (nn.Module.compile: same checkpoint keys; on 2 CPU cores it trains slower than channels-last eager and
# takes minutes to compile: docs/benchmarks.md, "Training throughput")
channels_last: auto
compile: false
# A stage folder holding last.ckpt but no final.ckpt (a killed run): auto continues it exactly (weights, optimiser,
# schedule, data order and random state) when the weight-determining config is the one its checkpoint recorded, and
# stops naming the keys that differ otherwise; force continues it with the new values (listed in metrics.json);
# never trains the stage again from its start
resume: auto
fail_on_nonfinite: true  # NaN/Inf loss: true stops naming the step and batch; false skips the batch and counts it
# After a dual-stream run that ends with stage three: train this PoseNet (a conf/model name) on the same
# backbone for the steps of stages one + three, into <exp_dir>/baseline-<model>/, and print it beside the
# dual-stream rows (null: no baseline)
baseline: posenet_rgb
evaluate_at_end: true    # evaluate each stage on the test split (per condition) when it finishes

# Iteration budgets and learning-rate factors of each stage (the CPU default; experiment=paper sets the paper's)
stages:
  separate:
    max_steps: 200          # optimiser steps of stage one (both streams at once); paper: ~30k
    lr_scale: 1.0           # multiplies optimizer.lr
    val_every: 100          # validate every N steps
  finetune_fc:
    max_steps: 300          # steps on precomputed stream features (cheap); paper: 10-15k
    lr_scale: 1.0
    val_every: 150
    feature_crops: 4        # random crops per training frame whose frozen features are computed once
    feature_batch_size: 128 # batch size of the feature-space training
  finetune_all:
    max_steps: 60           # paper: ~20k
    lr_scale: 0.1           # the paper's 0.8x is for SGD; with Adam 0.1x (docs/results.md; experiment=paper: 0.8)
    val_every: 60
    freeze_bn: false        # true: batch-norm statistics stay stage two's (layers in eval mode; weights still train)
    # true: when stage three ends worse on validation than stage two did in any term of the objective below
    # (position or orientation), final.ckpt keeps stage two's weights (metrics.json: kept_start, worse_in); on
    # 400 frames training the streams again trades orientation for position. Off (with a warning) where the
    # validation frames are the test frames (a dataset without a validation split): the test split chooses nothing
    keep_better_start: true
  single:
    max_steps: 200          # PoseNet baselines (one network, one stage)
    lr_scale: 1.0
    val_every: 100

# What a job returns to a sweeper (python -m reloc.train -m ...; sweeps/README.md): a weighted sum of the
# final stage's validation metrics, lower is better. The default is metres + 0.02 x degrees (1 degree counts
# like 2 cm, so the paper's typical 0.3-0.5 m / 3-10 degree errors weigh both terms). Change a weight with
# objective.metrics={val/median_orientation_deg:0.05} (0 turns a term off), add one with
# ++objective.metrics={val/depth/median_position_m:1}; stage one also logs val/color/... and val/depth/...
objective:
  metrics:
    val/median_position_m: 1.0        # the final stage's primary head (stage one: the mean of its two streams)
    val/median_orientation_deg: 0.02

# Multirun (-m): every job trains in its own folder ${paths.output_root}/sweeps/<sweep.name>/<time>/<job number>/
# and writes status.json there (ok + objective + metrics, or failed + error + traceback)
sweep:
  name: ${name}           # the sweep folder's name (the sweeps/*.yaml files set their own)
  max_failure_rate: 0.5   # fraction of a sweep's jobs that may fail before it stops (Optuna: per batch of n_jobs trials)
  summarize: true         # write summary.csv/summary.md/objective.png into the sweep folder when it ends (reloc.summarize)

hydra:
  callbacks:
    sweep_jobs:           # records failed jobs and applies sweep.max_failure_rate (reloc.experiment.sweep.SweepCallback)
      _target_: reloc.experiment.sweep.SweepCallback
    output_root:          # an unwritable paths.output_root: one line naming the key (reloc.common.cli.OutputRootCheck)
      _target_: reloc.common.cli.OutputRootCheck
