# @package _global_
# Ablation: stop a sub-problem early once an epoch's mean loss is below 1e-3 (the option of
# Algorithm 1's implementation notes; 0 = always U epochs).
note: "ablation: learn.loss_threshold=1e-3"
learn:
  loss_threshold: 1.0e-3
