# @package _global_
# Dueling DQN: Q = V + A − mean_a A.
defaults:
  - dqn
algo:
  name: dueling_dqn
  dueling: true
