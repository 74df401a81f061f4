# @package _global_
# Algorithm 1 reading: per iteration (Table 1's N target updates in one iteration;
#   learn.update_every=iteration in the _iteration lines: docs/runaway.md)
# Paper Fig. 5 at Table 1's budget (5 DOF, U=80, 2400 samples, init none) under Table 1's
# reading of Algorithm 1: N = 2 target updates per *iteration* (learn.update_every=iteration,
# 2,400 gradient steps an iteration), not the text's per-episode one (fig5_u80_5dof: 5x more
# fitting). DPN, DDPN, the per-step DQNs (no reading: they learn per env step) and the DQNs
# under this schedule and DPN's loss (the _iteration lines: only the target differs), 5 seeds
# a line, the paper's repetitions. Why both readings: docs/runaway.md.
#   dpnlab sweep experiment=fig5_u80_iteration
# Measured on one core of the 2-vCPU AMD EPYC kind, beside another job: a DPN seed 16-29 min, a
# DDPN seed 20-35 min, a dqn_iteration seed 14-18 min, the per-step DQN and Dueling DQN lines
# 11 and 9 min for their 5 seeds (docs/experiment-log.md).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_u80_iteration: Table 1 (U=80, 2400 samples), 5 DOF, init none, N target updates per iteration, 5 seeds"
threads: 1
task:
  n_dof: 5
tracking:
  experiment: fig5_u80_iteration
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      line: ddpn_iteration,dpn_iteration,dqn,dueling_dqn,dqn_iteration,dueling_dqn_iteration
