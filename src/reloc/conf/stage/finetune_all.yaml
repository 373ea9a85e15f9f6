# Stage three: everything trainable at stages.finetune_all.lr_scale (0.8) x the base learning rate
name: finetune_all
init_from: auto   # checkpoint to start from; auto: ${paths.exp_dir}/finetune_fc/final.ckpt (trained first if missing)
