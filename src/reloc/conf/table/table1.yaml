# Table I: depth encodings. PoseNet on each depth encoding alone against PoseNet on colour.
defaults:
  - schema          # reloc.report.table_config.TableConfig: typed keys
  - _self_
name: table1
title: "Table I: Relocalization with different depth image encodings (PoseNet)"
conditions: [normal]   # test conditions shown (a pair of columns each when several); all: every test frame
scenes: null           # null: the runs' own data; a list of scene folders under a dataset root (Table III)
improvement: null      # {baseline: <row>, model: <row>}: an improvement-in-percent table
rows:                  # row id -> run (a key of runs:), stage, head and the labels shown; <head>/refined: the
                       # head's poses refined against the scene map of the run's training frames (refine=gicp)
  rgb: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB}
  rgb_refined: {run: posenet_rgb, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: RGB}
  single: {run: posenet_depth_single, stage: single, head: pose, architecture: PoseNet, input: Single depth}
  single_refined: {run: posenet_depth_single, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: Single depth}
  triple: {run: posenet_depth_triple, stage: single, head: pose, architecture: PoseNet, input: Triple-depth}
  triple_refined: {run: posenet_depth_triple, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: Triple-depth}
  normals: {run: posenet_depth_normals, stage: single, head: pose, architecture: PoseNet, input: Normalized depth}
  normals_refined: {run: posenet_depth_normals, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: Normalized depth}
  jet: {run: posenet_depth_jet, stage: single, head: pose, architecture: PoseNet, input: Colorized depth}
  jet_refined: {run: posenet_depth_jet, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: Colorized depth}
  mnd: {run: posenet_depth_mnd, stage: single, head: pose, architecture: PoseNet, input: MND}
  mnd_refined: {run: posenet_depth_mnd, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: MND}
