# reloc export: python -m reloc.export [the training run's overrides] [ckpt_path=...] [out_dir=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint (as python -m reloc.evaluate does).
defaults:
  - train
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)
  - _self_

ckpt_path: null     # a checkpoint to export; null: ${paths.exp_dir}/<stage>/final.ckpt of this run
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)
out_dir: null       # null: <checkpoint folder>/export[-<checkpoint name unless final>]
head: null          # null: the primary head (fused | pose | stage one: color); or color | depth of a dual-stream checkpoint
formats: [torchscript, onnx]  # model.ts (torch.jit.trace) and/or model.onnx
batch_size: 2       # batch of the example inputs the models are traced with (the exported models take any batch)
short_side: null    # recorded in export.json (and used for frame_size); null: the checkpoint's
frame_size: null    # [H, W] of the camera's frames: also export pipeline.ts/.onnx (encoding + crop + network, batch 1)
check: true         # compare the exported models with PyTorch on random inputs of batch batch_size + 1
atol: 1.0e-4        # largest accepted difference of a pose value in that check
onnx:
  opset: 18         # ONNX opset (>= 17)
  exporter: auto    # auto: torch.export-based (dynamo), the TorchScript-based one if that fails | dynamo | legacy

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:
    dir: ${paths.exp_dir}/multirun/export-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
