# Table IV: challenging conditions (normal, fast movement, dynamic, night-time), PoseNet against the
# dual-stream CNN, with the improvement in percent.
defaults:
  - schema          # reloc.report.table_config.TableConfig: typed keys
  - _self_
name: table4
title: "Table IV: Indoor relocalization in challenging conditions"
conditions: [normal, fast, dynamic, night]  # test conditions shown (a pair of columns each); all: every test frame
scenes: null           # null: the runs' own data; a list of scene folders under a dataset root (Table III)
improvement: {baseline: posenet, model: dual_stream}  # improvement of the model row over the baseline row
rows:                  # row id -> run (a key of runs:), stage, head and the labels shown; <head>/refined: the
                       # head's poses refined against the scene map of the run's training frames (refine=gicp)
  posenet: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB}
  posenet_refined: {run: posenet_rgb, stage: single, head: pose/refined, architecture: "PoseNet, refined against the map", input: RGB}
  dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Dual-stream CNN, input: RGB-MND depth (3+3)}
  dual_stream_refined: {run: dual_stream, stage: finetune_all, head: fused/refined, architecture: "Dual-stream CNN, refined against the map", input: RGB-MND depth (3+3)}
