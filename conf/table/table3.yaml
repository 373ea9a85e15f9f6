# Table III: per-scene Microsoft 7-Scenes, PoseNet against the dual-stream CNN (needs sevenscenes_root=...).
# Each run trains once per scene with data=sevenscenes data.root=${sevenscenes_root}/<scene>.
name: table3
title: "Table III: Median relocalization error on Microsoft 7-Scenes"
conditions: [all]      # test conditions shown; all: every test frame of the scene
scenes: [chess, fire, heads, office, pumpkin, redkitchen, stairs]  # scene folders under sevenscenes_root
scene_data: sevenscenes  # the data= config of a scene
improvement: null      # {baseline: <row>, model: <row>}: an improvement-in-percent table
rows:                  # row id -> run (a key of runs:), stage, head and the labels shown (one column each)
  posenet_rgb: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB}
  dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Dual-stream, input: RGB-MND}
