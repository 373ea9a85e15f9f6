# The orientation weights λ (loss.<stream>.beta) of the two streams, searched with Optuna's TPE sampler.
#   python -m reloc.train -m --config-name lambda_optuna [+stage=separate] [experiment=smoke]
# Each trial trains in outputs/sweeps/lambda_optuna/<time>/<trial>/ and returns the objective
# (conf/train.yaml objective.metrics; lower is better); Optuna's best is in optimization_results.yaml there.
defaults:
  - train
  - override hydra/sweeper: optuna
  - _self_

baseline: null   # no same-budget PoseNet RGB after each dual-stream job

sweep:
  name: lambda_optuna

hydra:
  sweeper:
    sampler:
      seed: 0                 # the same trials for the same results
      n_startup_trials: 6     # random trials before TPE models the results (Optuna's default 10)
    direction: minimize
    study_name: lambda
    storage: null             # e.g. sqlite:///lambda.db to keep the study (and continue it later)
    n_trials: 20              # trials in all
    n_jobs: 2                 # trials asked at once (a batch; the local launcher runs them one after the other)
    max_failure_rate: ${sweep.max_failure_rate}  # failed trials allowed per batch (of n_jobs) before the sweep stops
    params:
      # log-uniform around the paper's 250 (colour) and 300 (depth)
      loss.color.beta: tag(log, interval(10, 2000))
      loss.depth.beta: tag(log, interval(10, 2000))
