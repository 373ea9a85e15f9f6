# SLURM through submitit (hydra-submitit-launcher's submitit_slurm): every job of a multirun is one
# sbatch job (an array for a sweep); see docs/cluster.md.
#   python -m reloc.train -m hydra/launcher=slurm hydra.launcher.partition=gpu seed=0,1,2
#   python -m reloc.train -m hydra/launcher=slurm trainer=ddp trainer.devices=4 trainer.num_nodes=2
# One task per GPU: SLURM starts trainer.devices tasks on each of trainer.num_nodes nodes and
# Lightning's SLURMEnvironment reads each task's rank, so trainer.devices must be a number here.
# These keys are resolved against the job's config when the sweep is launched (so trainer.* and name
# are the command line's values; a key swept with -m keeps its base value here).
defaults:
  - submitit_slurm
  - _self_
partition: null                        # sbatch --partition (null: the cluster's default)
account: null                          # sbatch --account
qos: null                              # sbatch --qos
constraint: null                       # sbatch --constraint (e.g. a GPU type)
timeout_min: 1440                      # wall-clock limit of each job, minutes
cpus_per_task: 8                       # CPU cores per task (= per GPU): DataLoader workers + the main process
mem_gb: 64                             # memory per node, GB
gpus_per_node: ${trainer.devices}      # one GPU per task
tasks_per_node: ${trainer.devices}     # one task (DDP process) per GPU
nodes: ${oc.select:trainer.num_nodes,1}  # trainer.num_nodes of trainer=ddp
name: reloc-${name}                    # SLURM job name (squeue, sacct)
submitit_folder: ${hydra.sweep.dir}/submitit/%j  # sbatch script, stdout/stderr logs and pickles of each job
signal_delay_s: 120                    # SIGUSR1 this long before the time limit
max_num_timeout: 0                     # resubmissions after a time-out (each resumes the stage's last.ckpt)
array_parallelism: 64                  # jobs of a sweep that run at once
setup: null                            # shell lines run before srun (e.g. ["module load cuda", "source .venv/bin/activate"])
