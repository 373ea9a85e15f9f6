_target_: lightning.Trainer
accelerator: auto         # cpu|gpu|auto
devices: 1                # number of devices (trainer=ddp for several)
precision: 32-true        # 16-mixed / bf16-mixed on GPUs
log_every_n_steps: 10
enable_progress_bar: true # progress bar with it/s and ETA
enable_model_summary: true  # print the layer table at the start of each stage
deterministic: false      # true asks torch for deterministic kernels (slower on GPU); CPU runs are deterministic for a seed
gradient_clip_val: null
num_sanity_val_steps: 0
