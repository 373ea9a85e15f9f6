output_root: outputs                 # relative to the current working directory
exp_dir: ${paths.output_root}/${name}  # one folder per experiment; one subfolder per stage
