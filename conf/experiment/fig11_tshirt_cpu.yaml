# @package _global_
# Alias of `experiment=fig11_tshirt budget=cpu` (conf/budget/fig11_tshirt/cpu.yaml): Paper
# Fig. 11 sized for a laptop, under the name its runs are filed under.
#   dpnlab sweep experiment=fig11_tshirt_cpu
defaults:
  - fig11_tshirt
  - override /budget/fig11_tshirt@_global_: cpu
