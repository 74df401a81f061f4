# @package _global_
# Ablation: more epochs per target update (U = 10; the paper's 80 is a budget of ~1 h a run):
# does the cut in U cost learning?
note: "ablation: learn.epochs=10"
learn:
  epochs: 10
