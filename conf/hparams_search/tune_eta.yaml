# @package _global_
# η searched, not gridded: Optuna's TPE over log-uniform η in [0.01, 20], maximising the final
# train/avg_reward of each trial (a whole dpnlab run, one MLflow child run of the sweep's parent).
#   dpnlab sweep hparams_search=tune_eta                   (the old form experiment=tune_eta is an alias of it)
#   dpnlab sweep hparams_search=tune_eta algo=dpn hydra.sweeper.n_trials=40 hydra.sweeper.study_name=mine
# The study lives in runs/optuna.db under its study_name: the same command again adds
# n_trials more trials to it. The best η: optimization_results.yaml in the sweep dir.
# The name carries the task (its experiment: the reacher's n_dof), algo, init and the budget
# (I iterations, M episodes, T steps, E memory, N target updates, U epochs, L demos, K init
# updates), so that a study only ever compares trials of one budget; a study_name of your own
# is used as given.
# A trial whose job does not finish (diverged, failed, invalid) is FAILED in the study (no
# value: TPE leaves it out, it is never "best") and the study goes on: max_failure_rate 1.0,
# since the plugin's check would only stop on a job that raises, and a dpnlab job returns its
# summary instead (dpnlab.tune).
defaults:
  - override /hydra/sweeper: optuna

hydra:
  sweeper:
    direction: maximize
    n_trials: 20
    n_jobs: 1                    # trials asked per batch (with hydra/launcher=joblib, the parallel ones)
    max_failure_rate: 1.0        # failed trials never end the study (see above)
    study_name: "tune_eta-${task.experiment}-${algo.name}-${init.name}-I${iterations}-M${learn.episodes}-T${learn.steps}-E${learn.memory}-N${learn.target_updates}-U${learn.epochs}-L${learn.demo_samples}-K${learn.init_updates}"
    storage:
      _target_: dpnlab.tune.optuna_storage
      url: sqlite:///${hydra.runtime.cwd}/runs/optuna.db   # absolute: the folder dpnlab was started in
    params:
      eta: tag(log, interval(0.01, 20))
