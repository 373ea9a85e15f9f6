# reloc evaluation: python -m reloc.evaluate [the training run's overrides] [+stage=...] [ckpt_path=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint.
defaults:
  - train
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)
  - _self_

ckpt_path: null     # a checkpoint to evaluate; null: ${paths.exp_dir}/<stage>/final.ckpt of this run
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)
split: test         # test | val | train
out_dir: null       # null: <checkpoint folder>/eval-<split>[-bayes<N>][-<checkpoint name unless final>]
report: true        # also write table.md and the figures (reloc.report)
bayesian:
  samples: 0        # 0/1: deterministic (centre crop, dropout off); N > 1: N random crops, dropout on (paper: 30)
  dropout: true     # keep dropout active while sampling (false: random crops only)
  max_rows: 512     # at most this many rows (frames x samples) per network pass; a frame's samples stay together

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:            # multirun (-m): Hydra's multirun.yaml goes under the experiment folder
    dir: ${paths.exp_dir}/multirun/evaluate-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
