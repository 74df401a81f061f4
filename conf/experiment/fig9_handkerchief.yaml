# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 9: flipping a handkerchief (Table 2), Dueling DPN vs Dueling DQN, with and
# without prior-policy initialisation, with the supervised and random reference lines.
#   dpnlab sweep experiment=fig9_handkerchief
# Measured wall times (2 cores, threads=1; machines as in docs/performance.md): on the
# Sapphire-Rapids Xeon DDPN+demo 98 min a seed alone, Dueling DQN+demo 13 min (seed 0) and
# 29 min (seeds 1-2 as a group), supervised + random 15 min (seed 0). On the Xeon @ 2.00 GHz,
# each with another run beside it: Dueling DQN without demos, seeds 0-2 as a group, 75 min;
# DDPN+demo 132 min (seed 1, one core), 117 min (seed 0) and ~115 min (seed 2); Dueling DQN+demo
# 87 min for seeds 0-2 as a group; random 83 min and supervised 72 min for seeds 0-2 as a group;
# DDPN without demos: seed 2 99 min on one core, seeds 0-1 as a group with threads=2 (side by
# side) 158 min, 100 of them on one core while seed 2 ran beside it.
defaults:
  - override /task: handkerchief
tracking:
  experiment: fig9_handkerchief
seeds: [0, 1, 2]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      line: ddpn,ddpn_demo,dueling_dqn,dueling_dqn_demo,dueling_dqn_episode,dueling_dqn_episode_demo,supervised,random
