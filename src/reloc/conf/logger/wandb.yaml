# Weights & Biases: one run per stage, named <name>/<stage> (<name>/<stage>#<job> in a multirun), job_type the
# stage, grouped by experiment; a multirun's runs are also tagged sweep:<sweep.name>/<time> (its sweep folder).
# The run's config is the full resolved training config; metrics, and the end-of-stage figures (eval-test/...).
wandb:
  _target_: reloc.experiment.loggers.StageWandbLogger
  project: reloc
  group: ${name}           # runs of one experiment are grouped
  save_dir: ${paths.exp_dir}  # runs are written under ${paths.exp_dir}/wandb/
  # null: offline unless WANDB_MODE, WANDB_API_KEY or a wandb login say otherwise; upload offline runs later
  # with `wandb sync <exp_dir>/wandb/offline-run-*`
  offline: null
  log_model: false         # true: each stage's final.ckpt and best.ckpt as one artifact model-<name>-<stage>
  # with log_model: mutable copies the checkpoints into wandb's staging folder ($WANDB_DATA_DIR, default
  # ~/.local/share/wandb) until uploaded; immutable uploads them from the stage folder (do not retrain before a sync)
  add_file_policy: mutable
  tags: []                 # extra run tags
