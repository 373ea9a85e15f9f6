# One progress bar per stage in a terminal (its place in the job, the step out of the stage's max_steps, the job's
# time left), a log line every `every` steps (null: about ten a stage) when the output is not a terminal (CI,
# nohup, a pipe): reloc.experiment.progress
progress_bar:
  _target_: reloc.experiment.progress.stage_progress
  refresh_rate: 10
  every: null
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
