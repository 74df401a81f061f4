# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# The budget effect on Fig. 5 and Fig. 7: U = 3, 10, 30, 80 epochs per target update
# at Table 1's other values (2400 samples, 5 DOF, init none), DDPN and DPN, 2 seeds. Shows
# whether "DDPN >= DPN" and the Fig. 7 verdict (bellman_error) change with U.
#   dpnlab sweep experiment=fig5_uscan          (runs U = 30 and 10)
#   dpnlab report report.experiment=fig5_cpu,fig5_uscan,fig5_u80_5dof \
#     report.filter="params.\`init.name\` = 'none'"
#   dpnlab claims        (claims u_ddpn_ge_dpn, u_fig7_lower_bellman: one verdict per U)
# This preset sweeps only U = 30 and 10: the scan's other two cells are runs of other presets
# with exactly this config (checked key by key with dpnlab.config.compose): U = 3 is fig5_cpu's
# ddpn/dpn init=none (seeds 0, 1), U = 80 is fig5_u80_5dof's ddpn/dpn, and the per-step DQNs
# of both (learn.epochs is unused by their schedule) are the Fig. 7 baseline at every U. A
# current-code rerun of fig5_cpu's DDPN seed 0 (iterations 1-2) gave its stored metrics bit
# for bit. Running U = 3 and 80 again here would add ≈ 2.5 h on 2 cores for the same numbers
# (add them to the sweep below to do it anyway). fig5_cpu's runs have no archive (their store
# was lost with its machine): for U = 3 rerun
#   dpnlab sweep experiment=fig5_cpu init=none algo=ddpn,dpn
# U = 80 is docs/results/fig5_u80_5dof (`dpnlab import docs/results/fig5_u80_5dof`).
# Wall time on 2 CPU cores, two one-thread jobs. Estimated from bench/bench_update.py on the
# Sapphire-Rapids Xeon: per seed DDPN ≈ 10, 29 min and DPN ≈ 8, 23 min at U = 10, 30. Measured
# on the Xeon @ 2.00 GHz (no AMX; the test suite running beside it):
#   dpnlab sweep experiment=fig5_uscan learn.epochs=10     (the U = 10 cell alone)
# DPN 64 min, DDPN 78 min per 2-seed group job (the suite beside them most of the time).
#   dpnlab sweep experiment=fig5_uscan learn.epochs=30     (the U = 30 cell alone)
# measured on the same machine, nothing else running (stopped after iterations 4-5 and
# resumed): DPN 88 min, DDPN 115 min per 2-seed group job (the seeds in turn on one core;
# iterations 2-16 5.3-6.4 / 6.4-8.3 min each).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_uscan: U = 30, 10 at Table 1's other values, 5 DOF, init none, DDPN/DPN, 2 seeds (U = 3: fig5_cpu, U = 80: fig5_u80_5dof)"
threads: 1
task:
  n_dof: 5
tracking:
  experiment: fig5_uscan
seeds: [0, 1]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn
      learn.epochs: 30,10
