# DDP over CPU processes (gloo backend): the distributed code paths without a GPU, e.g. to test them.
#   python -m reloc.train experiment=smoke trainer=ddp_cpu [trainer.devices=2]
# ddp_spawn starts the workers with torch.multiprocessing, so it also runs under pytest and the
# submitit launchers (trainer.strategy=ddp instead re-runs the command once per extra process).
defaults:
  - default
  - _self_
accelerator: cpu
strategy: ddp_spawn     # ddp_spawn | ddp
devices: 2              # processes (each with cpu cores / devices threads)
num_nodes: 1
sync_batchnorm: false   # SyncBatchNorm needs GPUs
