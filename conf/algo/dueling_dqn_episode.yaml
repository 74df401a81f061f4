# @package _global_
# Dueling DQN under DPN's schedule (Algorithm 1): see dqn_episode.yaml.
defaults:
  - dueling_dqn
algo:
  name: dueling_dqn_episode
  loss: mse            # DPN's loss (Eq. 14), not DQN's huber: the target is the only difference left
learn:
  update_every: episode
