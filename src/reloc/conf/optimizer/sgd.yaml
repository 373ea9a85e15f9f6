# The paper's solver: SGD, momentum 0.9, base lr 1e-5 (with pretrained weights)
_target_: torch.optim.SGD
_partial_: true
lr: 1.0e-5
momentum: 0.9
weight_decay: 0.0
