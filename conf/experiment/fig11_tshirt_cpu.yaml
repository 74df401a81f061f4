# @package _global_
# Paper Fig. 11 sized for a laptop: 28 min measured on 2 CPU cores (40 runs, the Sapphire-Rapids Xeon).
#   dpnlab sweep experiment=fig11_tshirt_cpu
# Scaled down from `fig11_tshirt`: U = 10 (paper: 30); 5 seeds (paper: 3 runs). Kept: the
# paper's 80 demonstrations + 120 samples (3 iterations of M=5, T=8). `line` pairs algo with
# init: supervised needs demos, random none; the _episode lines are Dueling DQN under DPN's
# schedule and loss (only the target differs from ddpn).
defaults:
  - override /task: tshirt
  - override /hydra/launcher: joblib
note: "fig11_tshirt_cpu: 5 seeds, U=10 (paper: 3 runs, U=30); 80 demos + 120 samples as in the paper"
threads: 1
learn:
  epochs: 10
tracking:
  experiment: fig11_tshirt_cpu
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      line: ddpn_demo,dueling_dqn_demo,dueling_dqn_episode_demo,ddpn,dueling_dqn,dueling_dqn_episode,supervised,random
