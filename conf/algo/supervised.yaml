# @package _global_
# Baseline of the paper's figures: a classifier trained on the demonstrations' (s, a) pairs,
# then acting greedily. Needs demonstrations (init=demo is implied).
algo:
  name: supervised
  family: supervised
  dueling: false
learn:
  update_every: iteration
