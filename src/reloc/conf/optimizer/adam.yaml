_target_: torch.optim.Adam
_partial_: true     # the stage module completes it with its trainable parameters
lr: 1.0e-3          # base learning rate, with the warm-up + cosine schedule (stage three: stages.finetune_all.lr_scale x this)
weight_decay: 0.0
