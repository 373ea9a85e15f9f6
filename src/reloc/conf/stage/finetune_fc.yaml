# Stage two: only the concatenation + fully connected fusion layers train; streams frozen
name: finetune_fc
init_from: auto   # checkpoint to start from; auto: ${paths.exp_dir}/separate/final.ckpt (trained first if missing)
