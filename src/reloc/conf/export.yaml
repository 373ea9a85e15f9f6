# reloc export: python -m reloc.export [the training run's overrides] [ckpt_path=...] [out_dir=...] [...]
# Composes the same config groups as training (conf/train.yaml), so the overrides of a training run
# find that run's experiment folder and checkpoint (as python -m reloc.evaluate does).
defaults:
  - train
  - _self_
  - export_options   # its options, typed: reloc.common.options.ExportOptions  (after train: a typed root refuses keys its class lacks)
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)

# ckpt_path=..., and the other options of reloc.common.options.ExportOptions (types, defaults and what each
# does; python -m reloc.export --cfg job lists them with their values)
stage: null         # +stage=separate|finetune_fc|finetune_all|single picks that stage's final.ckpt;
                    # null: the last one that exists (finetune_all > finetune_fc > separate, or single)

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
  sweep:
    dir: ${paths.exp_dir}/multirun/export-${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
