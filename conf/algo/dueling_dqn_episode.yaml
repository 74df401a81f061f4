# @package _global_
# Dueling DQN under DPN's schedule (Algorithm 1): see dqn_episode.yaml.
defaults:
  - dueling_dqn
algo:
  name: dueling_dqn_episode
learn:
  update_every: episode
