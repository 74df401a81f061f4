# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# The same-schedule control for the DPP family's runaway at Table 1's budget: DQN and Dueling
# DQN under Algorithm 1's schedule and DPN's MSE loss (the `_episode` lines: only the target
# differs from DPN/DDPN), 5-DOF reacher, U=80, per-episode updates (the reading Fig. 5's
# fig5_u80_5dof runs used), 8 iterations (1200 samples: DPN/DDPN ran away from iteration 4-13).
#   dpnlab sweep experiment=fig5_u80_control
# If these run away too, the instability belongs to the schedule (12,000 Adam steps per
# iteration on <= 450 rows, bootstrapped at γ=0.99), not to DPP. One seed a job, one job at a
# time with one thread (≈ 6 min an iteration on one core here; wall times in docs/experiment-log.md).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_u80_control: _episode DQNs at Table 1's U=80, 8 iterations (1200 samples), per-episode updates"
threads: 1
iterations: 8
task:
  n_dof: 5
tracking:
  experiment: fig5_u80_control
hydra:
  launcher:
    n_jobs: 1
  sweeper:
    params:
      algo: dqn_episode,dueling_dqn_episode
      seed: 0,1,2,3,4
