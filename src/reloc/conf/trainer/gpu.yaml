defaults:
  - default
  - _self_
accelerator: gpu
precision: bf16-mixed   # bf16 autocast (the float32 range: no loss scaling); 16-mixed for GPUs without bf16
# with the GPU: channels_last (auto) in conf/train.yaml, data.pin_memory (auto: pinned batches, copied without blocking)
