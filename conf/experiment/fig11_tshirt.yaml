# @package _global_
# Paper Fig. 11: folding a t-shirt (Table 3, Algorithm 3's reward), Dueling DPN vs Dueling
# DQN with and without prior-policy initialisation, supervised and random reference lines.
#   dpnlab sweep experiment=fig11_tshirt
defaults:
  - override /task: tshirt
tracking:
  experiment: fig11_tshirt
seeds: [0, 1, 2]   # trained together in one process per job (dpnlab.group)
hydra:
  sweeper:
    params:
      line: ddpn,ddpn_demo,dueling_dqn,dueling_dqn_demo,dueling_dqn_episode,dueling_dqn_episode_demo,supervised,random
