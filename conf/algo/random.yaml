# @package _global_
# Baseline: uniform random actions, no learning.
algo:
  name: random
  family: random
  dueling: false
learn:
  update_every: iteration
