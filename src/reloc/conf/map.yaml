# reloc scene map: python -m reloc.map [data=...] [refine.map.voxel=...] [out=/path/map.npz]
# Builds (or finds in $RELOC_CACHE/maps) the map of a dataset's training frames that refinement aligns frames to
# (reloc.refine): the same data and refine groups as training, so a training run's overrides name its map.
defaults:
  - train
  - map_options        # typed: reloc.common.options.MapOptions (a typed root refuses keys its class lacks)
  - _self_
  - override hydra/job_logging: stdout   # log to the console only (no log file in the working directory)

out: null           # also write the map to this .npz file (default: only the cache)

hydra:
  run:
    dir: .          # nothing of Hydra's is written: no run folder,
  output_subdir: null  # no .hydra/ copy of the config, no log file
