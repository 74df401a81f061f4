# @package _global_
# η searched, not gridded: Optuna's TPE over log-uniform η in [0.01, 20], maximising the final
# train/avg_reward of each trial (a whole dpnlab run, one MLflow child run of the sweep's parent).
#   dpnlab sweep experiment=tune_eta                       (or: dpnlab sweep hydra/sweeper=optuna experiment=tune_eta)
#   dpnlab sweep experiment=tune_eta algo=dpn hydra.sweeper.n_trials=40 hydra.sweeper.study_name=mine
# The study lives in runs/optuna.db under its study_name: the same command again adds
# n_trials more trials to it. The best η: optimization_results.yaml in the sweep dir.
defaults:
  - override /hydra/sweeper: optuna

hydra:
  sweeper:
    direction: maximize
    n_trials: 20
    n_jobs: 1                    # trials asked per batch (with hydra/launcher=joblib, the parallel ones)
    study_name: tune_eta-${task.name}-${algo.name}
    storage:
      _target_: dpnlab.tune.optuna_storage
      url: sqlite:///${hydra.runtime.cwd}/runs/optuna.db   # absolute: the folder dpnlab was started in
    params:
      eta: tag(log, interval(0.01, 20))
