# @package _global_
# Paper Fig. 9: flipping a handkerchief (Table 2), Dueling DPN vs Dueling DQN, with and
# without prior-policy initialisation, with the supervised and random reference lines.
#   dpnlab sweep experiment=fig9_handkerchief
defaults:
  - override /task: handkerchief
tracking:
  experiment: fig9_handkerchief
seeds: [0, 1, 2]   # trained together in one process per job (dpnlab.group)
hydra:
  sweeper:
    params:
      line: ddpn,ddpn_demo,dueling_dqn,dueling_dqn_demo,dueling_dqn_episode,dueling_dqn_episode_demo,supervised,random
