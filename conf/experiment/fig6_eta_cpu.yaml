# @package _global_
# Alias of `experiment=fig6_eta budget=cpu` (conf/budget/fig6_eta/cpu.yaml): Paper Fig. 6 sized
# for a laptop, the name its archive (docs/results/fig6_eta_cpu) and MLflow experiment carry.
#   dpnlab sweep experiment=fig6_eta_cpu
defaults:
  - fig6_eta
  - override /budget/fig6_eta@_global_: cpu
