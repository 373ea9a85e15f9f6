# TensorBoard, no account needed: tensorboard --logdir ${paths.exp_dir}/tensorboard (a sweep: --logdir <sweep folder>)
# One run folder per stage, tensorboard/<stage> (a stage trained again from scratch: <stage>-1, ...), with the
# metrics, the resolved config as text and HParams, and the end-of-stage evaluation figures (eval-test/...).
tensorboard:
  _target_: reloc.experiment.loggers.StageTensorBoardLogger
  save_dir: ${paths.exp_dir}
  name: tensorboard
  version: null            # null: the stage's folder as above; a string: that folder
