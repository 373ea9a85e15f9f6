# reloc evaluation: python -m reloc.evaluate [the training run's overrides] [+stage=...] [ckpt_path=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint.
defaults:
  - train
  - _self_
  - evaluate_options   # its options, typed: reloc.common.options.EvaluateOptions  (after train: a typed root refuses keys its class lacks)
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)

# ckpt_path=..., and the other options of reloc.common.options.EvaluateOptions (types, defaults and what each
# does; python -m reloc.evaluate --cfg job lists them with their values)
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:            # multirun (-m): Hydra's multirun.yaml goes under the experiment folder
    dir: ${paths.exp_dir}/multirun/evaluate-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
