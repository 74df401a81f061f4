# @package _global_
# fig5_cpu at 15 DOF (the paper's second arm size): the "more so with more DOF" half of
# Fig. 5's claim, set beside fig5_cpu's 5-DOF runs. Init none only, DPN/DDPN against DQN
# under both schedules; 2 seeds, U=3, 2400 samples (24 min measured on 2 cores, two jobs at a time).
#   dpnlab sweep experiment=fig5_cpu_15dof
#   dpnlab report report.experiment=fig5_cpu,fig5_cpu_15dof report.filter="params.\`init.name\` = 'none'"
defaults:
  - fig5_cpu
note: "fig5_cpu_15dof: 15-DOF, init none, 2 seeds, U=3 (paper: 5 seeds, U=80); 2400 samples as in the paper"
task:
  n_dof: 15
tracking:
  experiment: fig5_cpu_15dof
seeds: [0, 1]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      init: none
      algo: ddpn,dpn,dqn,dqn_episode
