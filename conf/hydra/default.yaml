# @package hydra
run:
  dir: ${paths.exp_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
