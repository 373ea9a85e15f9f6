tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.exp_dir}
  name: tensorboard
  version: null
