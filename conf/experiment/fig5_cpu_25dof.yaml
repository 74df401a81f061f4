# @package _global_
# fig5_cpu_15dof at 25 DOF (the paper's third arm size): a third point of Fig. 5's DOF trend.
# DPN/DDPN against per-step DQN, no demos, 2 seeds trained together per job, U=3, 2400 samples
# (32 min measured, one job at a time).   dpnlab sweep experiment=fig5_cpu_25dof
defaults:
  - fig5_cpu_15dof
note: "fig5_cpu_25dof: 25-DOF, init none, 2 seeds, U=3 (paper: 5 seeds, U=80); 2400 samples as in the paper"
task:
  n_dof: 25
tracking:
  experiment: fig5_cpu_25dof
hydra:
  launcher:
    n_jobs: 1
  sweeper:
    params:
      algo: ddpn,dpn,dqn
