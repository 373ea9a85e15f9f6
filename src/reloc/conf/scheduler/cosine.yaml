# Linear warm-up, then cosine decay to final_factor x the learning rate at the stage's last step
# (every stage passes its own max_steps as total_steps)
_target_: reloc.experiment.stages.schedules.warmup_cosine
_partial_: true
warmup_fraction: 0.05   # of the stage's steps
final_factor: 0.01      # learning rate at the end / at the peak
