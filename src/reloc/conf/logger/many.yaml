# TensorBoard and W&B together: the same metrics, config and figures on both
defaults:
  - tensorboard
  - wandb
