# Table III: per-scene Microsoft 7-Scenes, PoseNet and Bayesian PoseNet against the (Bayesian) dual-stream CNN
# (needs sevenscenes_root=...). Each run trains once per scene with data=sevenscenes data.root=${sevenscenes_root}/<scene>;
# the Bayesian columns evaluate the same checkpoints with MC dropout and `bayesian` random crops per frame
# (written to <stage>/eval-test-bayes<N>/, as `python -m reloc.evaluate bayesian.samples=N`).
defaults:
  - schema          # reloc.report.table_config.TableConfig: typed keys
  - _self_
name: table3
title: "Table III: Median relocalization error on Microsoft 7-Scenes"
conditions: [all]      # test conditions shown; all: every test frame of the scene
scenes: [chess, fire, heads, office, pumpkin, redkitchen, stairs]  # scene folders under sevenscenes_root
scene_data: sevenscenes  # the data= config of a scene
improvement: {baseline: posenet_rgb, model: dual_stream}  # with the average over the scenes
rows:                  # row id -> run (a key of runs:), stage, head, labels (one column each), bayesian: samples (0: off)
  posenet_rgbd: {run: posenet_rgbd_single, stage: single, head: pose, architecture: PoseNet, input: RGB-D}
  posenet_rgb_mnd: {run: posenet_rgb_mnd, stage: single, head: pose, architecture: PoseNet, input: RGB+MND}
  posenet_rgb: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB}
  posenet_mnd: {run: posenet_depth_mnd, stage: single, head: pose, architecture: PoseNet, input: MND}
  dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Dual-stream, input: RGB-MND}
  bayes_posenet_rgb: {run: posenet_rgb, stage: single, head: pose, architecture: Bayesian PoseNet, input: RGB, bayesian: 30}
  bayes_posenet_mnd: {run: posenet_depth_mnd, stage: single, head: pose, architecture: Bayesian PoseNet, input: MND, bayesian: 30}
  bayes_dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Bayesian Dual-stream, input: RGB-MND, bayesian: 30}
