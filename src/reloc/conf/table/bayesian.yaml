# Not a table of the paper: its Table III comparison of the Bayesian networks (MC dropout, 30 random crops per
# frame) with the deterministic ones, on the challenging conditions of Table IV (runs on the rendered benchmark
# and reuses Table IV's checkpoints: only the Bayesian evaluations are new). python -m reloc.reproduce table=bayesian
defaults:
  - schema          # reloc.report.table_config.TableConfig: typed keys
  - _self_
name: bayesian
title: "Bayesian PoseNet and Bayesian dual-stream CNN in challenging conditions"
conditions: [normal, fast, dynamic, night]
scenes: null
improvement: {baseline: bayes_posenet, model: bayes_dual_stream}
rows:
  posenet: {run: posenet_rgb, stage: single, head: pose, architecture: PoseNet, input: RGB}
  bayes_posenet: {run: posenet_rgb, stage: single, head: pose, architecture: Bayesian PoseNet, input: RGB, bayesian: 30}
  dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Dual-stream CNN, input: RGB-MND depth (3+3)}
  bayes_dual_stream: {run: dual_stream, stage: finetune_all, head: fused, architecture: Bayesian dual-stream CNN, input: RGB-MND depth (3+3), bayesian: 30}
