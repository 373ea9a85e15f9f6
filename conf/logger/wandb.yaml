wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: reloc
  group: ${name}           # runs of one experiment are grouped
  save_dir: ${paths.exp_dir}
  offline: null            # null: offline unless WANDB_API_KEY or a wandb login exists (then: wandb sync later)
  log_model: false         # upload checkpoints as artifacts only when asked
