# @package _global_
# Alias of `hparams_search=tune_eta` (conf/hparams_search/tune_eta.yaml), the Optuna search of η,
# kept for the command lines that name it as a preset: `dpnlab sweep experiment=tune_eta`.
defaults:
  - /hparams_search/tune_eta
