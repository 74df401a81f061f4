# @package _global_
# Paper Fig. 5 at Table 1 as printed, restricted to 5 DOF and init none (issue 16): DPN,
# Dueling DPN, DQN and Dueling DQN (per env step, Nature DQN), 2 seeds (paper: 5).
#   dpnlab sweep experiment=fig5_u80_5dof
# Wall time on 2 CPU cores, two one-thread jobs (not run in full yet; from bench/bench_update.py
# and bench/bench_loop.py): DDPN ≈ 75-80 min a seed, DPN ≈ 60 min, the DQNs a few minutes:
# ≈ 2.5-3 h for the sweep (the DDPN job is the long pole: 2 seeds one after another).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_u80_5dof: Table 1 as printed (U=80, 2400 samples), 5 DOF, init none, 2 seeds (paper: 5)"
threads: 1
task:
  n_dof: 5
tracking:
  experiment: fig5_u80_5dof
seeds: [0, 1]   # trained together in one process per job (dpnlab.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn,dqn,dueling_dqn
