# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 5 at Table 1 as printed, restricted to 5 DOF and init none: DPN,
# Dueling DPN, DQN and Dueling DQN (per env step, Nature DQN), the paper's 5 seeds.
#   dpnlab sweep experiment=fig5_u80_5dof
# Wall time on 2 CPU cores, measured (machines as in docs/performance.md). On the Sapphire-Rapids
# Xeon (one job per algo and seed, two at a time, one thread each): the DQNs 5-7 min per 2-seed
# group; DDPN iterations 1-3 96/300/500 s, then 550-780 s per full iteration (12,000 gradient
# steps) without flush_denormal (slowing as Adam's moments went denormal) and 272-292 s with it
# (the default): ≈ 75 min a DDPN seed with two at once, DPN less; ≈ 2.5 h for the sweep. On the
# Xeon @ 2.00 GHz (no AMX: ≈ 2.5x per step): DQN 7 min, Dueling DQN 9 min (2-seed groups), DPN
# seed 0 124.5 min (a second run beside it), DPN seed 1 diverged in iteration 12 after 96 min;
# a DDPN 2-seed group alone on the idle machine (threads=2, the seeds side by side) 161 min
# (seed 0 diverged in iteration 13, seed 1 finished); DPN seed 2 (one thread, a DDPN run beside
# it) diverged in iteration 8 after 53 min. On the AMD EPYC (Zen 3, AVX2), one thread each,
# side by side, little else running: DPN seed 3 87.1 min, DDPN seed 2 110.6 min (both finished);
# the DQN and Dueling DQN seeds 2-4 as 3-seed groups beside another training job: 13 and 17 min.
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_u80_5dof: Table 1 as printed (U=80, 2400 samples), 5 DOF, init none, 5 seeds"
threads: 1
task:
  n_dof: 5
tracking:
  experiment: fig5_u80_5dof
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn,dqn,dueling_dqn
