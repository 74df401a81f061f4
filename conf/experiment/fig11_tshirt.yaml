# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 11: folding a t-shirt (Table 3, Algorithm 3's reward), Dueling DPN vs Dueling
# DQN with and without prior-policy initialisation, supervised and random reference lines.
#   dpnlab sweep experiment=fig11_tshirt
#   dpnlab sweep experiment=fig11_tshirt budget=cpu   (U = 10: conf/budget/fig11_tshirt/cpu.yaml)
# Table 3 as printed (U=30, 80 demonstrations + 120 samples); 5 seeds (paper: 3 runs), two
# jobs at a time with one torch thread each. Measured: 34 min on 2 CPU cores (40 runs, the
# Sapphire-Rapids Xeon; the DDPN+demo and `_episode`+demo groups are the long jobs, 16-18 min).
defaults:
  - _self_
  - optional /budget/fig11_tshirt@_global_: ${budget}
  - override /task: tshirt
  - override /hydra/launcher: joblib
note: "fig11_tshirt: Table 3 as printed (U=30, 80 demos + 120 samples), 5 seeds (paper: 3 runs)"
threads: 1
tracking:
  experiment: fig11_tshirt
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      line: ddpn_demo,dueling_dqn_demo,dueling_dqn_episode_demo,ddpn,dueling_dqn,dueling_dqn_episode,supervised,random
