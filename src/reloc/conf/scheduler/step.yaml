# Step schedule of the paper: lr x gamma every step_size optimiser steps
_target_: torch.optim.lr_scheduler.StepLR
_partial_: true
step_size: 1000     # steps (the paper: 80 epochs of its Second Floor set)
gamma: 0.94
