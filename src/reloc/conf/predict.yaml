# reloc prediction: python -m reloc.predict input=/path/to/frames [the training run's overrides] [ckpt_path=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint (as python -m reloc.evaluate does).
defaults:
  - train
  - _self_
  - predict_options   # its options, typed: reloc.common.options.PredictOptions  (after train: a typed root refuses keys its class lacks)
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)

# ckpt_path=..., and the other options of reloc.common.options.PredictOptions (types, defaults and what each
# does; python -m reloc.predict --cfg job lists them with their values)
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:
    dir: ${paths.exp_dir}/multirun/predict-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
