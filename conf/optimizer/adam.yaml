_target_: torch.optim.Adam
_partial_: true     # the stage module completes it with its trainable parameters
lr: 1.0e-4          # base learning rate (stage three uses stages.finetune_all.lr_scale x this)
weight_decay: 0.0
