defaults:
  - tensorboard
  - wandb
