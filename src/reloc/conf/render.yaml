# python -m reloc.data.synth [overrides]: render the benchmark (reloc.data.synth).
# e.g. python -m reloc.data.synth synth.frames_per_sequence=50 out=/tmp/bench
defaults:
  - synth: default
  - override hydra/job_logging: stdout
  - _self_

out: null                     # root folder of rendered benchmarks; null = the cache used by ensure_benchmark ($RELOC_CACHE or ~/.cache/reloc, /rendered)
force: false                  # render again even if this config's scene folder already exists

hydra:
  run:
    dir: .                    # do not create outputs/<date> folders
  output_subdir: null         # do not write .hydra/ config copies
