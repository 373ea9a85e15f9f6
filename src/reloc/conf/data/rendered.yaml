# The embedded default: the rendered benchmark (generated and cached on first use)
defaults:
  - base
  - /synth@synth: default
  - _self_
source: rendered
root: null            # null: render data.synth (once, cached); a folder: read that 7-Scenes-layout scene instead
render_dir: null      # where rendered benchmarks are cached (null: $RELOC_CACHE/rendered)
