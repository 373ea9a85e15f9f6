# @package hydra
run:
  dir: ${paths.exp_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
sweep:      # multirun (-m): one folder per sweep, one per job (that job's experiment folder; reloc.experiment.sweep)
  dir: ${paths.output_root}/sweeps/${sweep.name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
