# reloc prediction: python -m reloc.predict input=/path/to/frames [the training run's overrides] [ckpt_path=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint (as python -m reloc.evaluate does).
defaults:
  - train
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)
  - _self_

ckpt_path: null     # a checkpoint to predict with; null: ${paths.exp_dir}/<stage>/final.ckpt of this run
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)
input: null         # a 7-Scenes sequence (or scene) folder or a TUM RGB-D sequence folder; null: `split` of data=...
input_format: auto  # auto (from the folder's files) | 7scenes | tum
split: test         # with input=null: test | val | train of the configured dataset
intrinsics: null    # null: camera-intrinsics.txt / the 7-Scenes or TUM default; a TUM preset (freiburg1|2|3) or [[fx,0,cx],[0,fy,cy],[0,0,1]]
depth_scale: null   # stored depth units per metre; null: 1000 (7-Scenes millimetres), 5000 (TUM)
max_dt: 0.02        # TUM: seconds within which a colour frame is paired with a depth image
short_side: null    # resize frames to this short side before the crop; null: the checkpoint's (data.short_side of its run)
head: null          # null: the primary head (fused | pose | stage one: color); or color | depth of a dual-stream checkpoint
out_dir: null       # null: <checkpoint folder>/predict-<input folder or split>[-bayes<N>][-<checkpoint name unless final>]
batch_size: null    # frames per network pass; null: data.eval_batch_size
num_workers: 1      # DataLoader workers decoding and resizing frames while the network runs (0: in turn); null: data.num_workers
min_valid_depth: 0.1  # frames with a valid depth in fewer of their pixels: the dual-stream network's colour stream gives the pose (flagged depth_fallback); a depth PoseNet refuses them
backend: auto       # auto (ONNX Runtime on a CPU, else eager PyTorch; sampling: eager) | eager | torchscript | onnx (reloc.inference.backends)
bayesian:
  samples: 0        # 0/1: deterministic (centre crop, dropout off); N > 1: N random crops, dropout on (paper: 30)
  dropout: true     # keep dropout active while sampling (false: random crops only)
  max_rows: 512     # at most this many rows (frames x samples) per network pass; a frame's samples stay together

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:
    dir: ${paths.exp_dir}/multirun/predict-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
