# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 5: learning curves on the n-DOF reacher, four algorithms, with and without
# prior-policy initialisation, five repetitions (160 runs of ≈ 1 h 50 min on 2 cores, bench/bench_table1.py: see fig5_cpu).
# Our DQNs run under both schedules: per env step (dqn, dueling_dqn: the classic one) and
# Algorithm 1's per-episode UpdatePNetwork (*_episode): the figure separates the smooth
# update from the schedule.   dpnlab sweep experiment=fig5
defaults:
  - override /task: reacher
tracking:
  experiment: fig5
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      task.n_dof: 5,15,25,50
      algo: dqn,dueling_dqn,dqn_episode,dueling_dqn_episode,dpn,ddpn
      init: none,demo
