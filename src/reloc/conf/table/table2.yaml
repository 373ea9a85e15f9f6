# Table II: network architectures for RGB-D input (PoseNet early fusion against the dual-stream CNN).
defaults:
  - schema          # reloc.report.table_config.TableConfig: typed keys
  - _self_
name: table2
title: "Table II: Network architectures with RGB-D images as input"
conditions: [normal]   # test conditions shown (a pair of columns each when several); all: every test frame
scenes: null           # null: the runs' own data; a list of scene folders under a dataset root (Table III)
improvement: null      # {baseline: <row>, model: <row>}: an improvement-in-percent table
rows:                  # row id -> run (a key of runs:), stage, head and the labels shown; <head>/refined: the
                       # head's poses refined against the scene map of the run's training frames (refine=gicp)
  posenet_rgb: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB (3)}
  posenet_rgb_refined: {run: posenet_rgb, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: RGB (3)}
  posenet_rgbd_single: {run: posenet_rgbd_single, stage: single, head: pose, architecture: PoseNet, input: RGB+single-depth (4)}
  posenet_rgbd_single_refined: {run: posenet_rgbd_single, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: RGB+single-depth (4)}
  posenet_rgb_mnd: {run: posenet_rgb_mnd, stage: single, head: pose, architecture: PoseNet, input: RGB+MND depth (6)}
  posenet_rgb_mnd_refined: {run: posenet_rgb_mnd, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: RGB+MND depth (6)}
  dual_stream_fc: {run: dual_stream, stage: finetune_fc, head: fused, architecture: Dual-stream CNN (fine-tuning fully connected layers), input: RGB-MND depth (3+3)}
  dual_stream_fc_refined: {run: dual_stream, stage: finetune_fc, head: fused/refined, architecture: "Dual-stream CNN (fine-tuning fully connected layers), refined against the map", input: RGB-MND depth (3+3)}
  dual_stream_all: {run: dual_stream, stage: finetune_all, head: fused, architecture: Dual-stream CNN (fine-tuning whole network), input: RGB-MND depth (3+3)}
  dual_stream_all_refined: {run: dual_stream, stage: finetune_all, head: fused/refined, architecture: "Dual-stream CNN (fine-tuning whole network), refined against the map", input: RGB-MND depth (3+3)}
