# Lightning DDP: one process per GPU, gradients averaged every step (docs/cluster.md).
#   python -m reloc.train trainer=ddp                        # all visible GPUs of this machine
#   python -m reloc.train trainer=ddp trainer.devices=4 trainer.num_nodes=2 hydra/launcher=slurm -m
# Each process trains on data.batch_size frames, so one step sees devices x num_nodes x data.batch_size.
# Validation medians are over all validation frames (gathered from every rank, padding duplicates
# dropped); only global rank zero writes final.ckpt, evaluates the test split and writes metrics.json.
defaults:
  - gpu
  - _self_
strategy: ddp           # ddp: Lightning re-runs the command once per extra GPU; ddp_spawn: spawned workers
devices: -1             # GPUs per node (-1: all visible); hydra/launcher=slurm|local need a number (e.g. 4)
num_nodes: 1            # machines (hydra/launcher=slurm requests this many nodes)
sync_batchnorm: false   # true: batch-norm statistics over the global batch (costs a collective per BN layer); worth it when data.batch_size per GPU is small (< 16)
