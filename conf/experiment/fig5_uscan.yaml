# @package _global_
# The budget effect on Fig. 5 and Fig. 7 (issue 16): U = 3, 10, 30, 80 epochs per target update
# at Table 1's other values (2400 samples, 5 DOF, init none), DDPN and DPN, 2 seeds. Shows
# whether "DDPN >= DPN" and the Fig. 7 verdict (bellman_error) change with U; the fig5_cpu
# results were measured at U=3.   dpnlab sweep experiment=fig5_uscan
# Wall time on 2 CPU cores, two one-thread jobs (not run in full yet; estimated from
# bench/bench_update.py, the update cost grows with U): per seed DDPN ≈ 3, 10, 29, 77 min and
# DPN ≈ 2.5, 8, 23, 61 min at U = 3, 10, 30, 80: ≈ 3.5 h for the sweep.
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_uscan: U = 3, 10, 30, 80 at Table 1's other values, 5 DOF, init none, DDPN/DPN, 2 seeds"
threads: 1
task:
  n_dof: 5
tracking:
  experiment: fig5_uscan
seeds: [0, 1]   # trained together in one process per job (dpnlab.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn
      learn.epochs: 80,30,10,3
