# The paper's comparisons (Tables I-IV): python -m reloc.reproduce table=table1|table2|table3|table4 [overrides]
# (table=bayesian: the Bayesian networks of Table III on the conditions of Table IV, not a table of the paper)
# Every training key of conf/train.yaml can be overridden (experiment=smoke, data=..., model.backbone=...):
# the overrides apply to every run a table needs, the run's own overrides (runs:) after them.
# Several tables: python -m reloc.reproduce -m table=table1,table2,table4 (runs shared by tables train once).
defaults:
  - train
  - reproduce_options  # typed: reloc.common.options.ReproduceOptions (a typed root refuses keys its class lacks)
  - table: table4
  - _self_

sevenscenes_root: null  # Table III: the Microsoft 7-Scenes folder holding chess/ fire/ heads/ office/ pumpkin/ redkitchen/ stairs/
baseline: null          # the tables train their own PoseNet runs (runs: below), no extra baseline per dual-stream run
retrain: false          # a finished run whose recorded config.yaml differs: false stops naming the keys, true retrains it

# The runs the tables draw from, defined once and shared (Tables II and IV use the same posenet_rgb and
# dual_stream): run key -> training overrides. A run trains under ${paths.output_root}/runs/<key>/
# (Table III: runs/7scenes-<scene>/<key>/), exactly like `python -m reloc.train <overrides> name=runs/<key>`.
runs:
  posenet_rgb: [model=posenet_rgb]                           # PoseNet on colour (Tables I-IV)
  posenet_depth_single: [model=posenet_depth, encoding=single]   # PoseNet on one depth encoding (Table I)
  posenet_depth_triple: [model=posenet_depth, encoding=triple]
  posenet_depth_normals: [model=posenet_depth, encoding=normals]
  posenet_depth_jet: [model=posenet_depth, encoding=jet]
  posenet_depth_mnd: [model=posenet_depth, encoding=mnd]
  posenet_rgbd_single: [model=posenet_rgbd_single]           # early fusion RGB + single depth, 4 channels (Table II)
  posenet_rgb_mnd: [model=posenet_rgb_mnd]                   # early fusion RGB + MND, 6 channels (Table II)
  dual_stream: []                                            # the dual-stream CNN, three stages (Tables II-IV)

hydra:
  run:
    dir: ${paths.output_root}/tables/${table.name}/hydra/${now:%Y-%m-%d_%H-%M-%S}  # this invocation's config and log
  sweep:
    dir: ${paths.output_root}/tables/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${table.name}
  callbacks:
    sweep_jobs:  # reloc.train's sweep bookkeeping (status.json, summary) is for training jobs: a no-op here
      _target_: hydra.experimental.callback.Callback
