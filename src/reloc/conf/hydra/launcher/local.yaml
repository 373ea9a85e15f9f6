# The same sweep as local processes through submitit (hydra-submitit-launcher's submitit_local): all
# jobs of the multirun start at once, each in its own process with submitit's logs; see docs/cluster.md.
#   python -m reloc.train -m hydra/launcher=local seed=0,1 experiment=smoke
# Every job sees GPUs 0 .. gpus_per_node-1 (CUDA_VISIBLE_DEVICES); 0 hides them all. With several
# GPUs per job use trainer=ddp trainer.strategy=ddp_spawn trainer.devices=N (the plain ddp strategy
# re-runs the command it was started with, which inside a submitit job is submitit's, not reloc.train).
defaults:
  - submitit_local
  - _self_
timeout_min: 1440                      # each job is stopped after this many minutes
gpus_per_node: ${trainer.devices}      # GPUs visible to each job
tasks_per_node: 1                      # one process per job (DDP processes are the trainer's business here)
cpus_per_task: null                    # not enforced by the local executor
name: reloc-${name}                    # job name in submitit's logs
submitit_folder: ${hydra.sweep.dir}/submitit/%j  # stdout/stderr logs and pickles of each job
