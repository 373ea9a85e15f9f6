# The embedded default: the rendered benchmark (generated and cached on first use)
defaults:
  - base
  - /synth@synth: default
  - _self_
source: rendered
root: null            # where rendered benchmarks are cached (null: $RELOC_CACHE/rendered)
