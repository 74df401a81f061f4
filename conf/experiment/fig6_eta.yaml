# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 6: effect of η on DPN and Dueling DPN, 5-DOF reacher, five repetitions.
#   dpnlab sweep experiment=fig6_eta
#   dpnlab sweep experiment=fig6_eta budget=cpu     (900 samples, U = 3: conf/budget/fig6_eta/cpu.yaml)
# One job at a time (Hydra's basic launcher, in both budgets); on a cluster give a launcher:
#   dpnlab sweep experiment=fig6_eta hydra/launcher=slurm   (docs/scale-out.md)
defaults:
  - _self_
  - optional /budget/fig6_eta@_global_: ${budget}
  - override /task: reacher
tracking:
  experiment: fig6_eta
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      algo: ddpn,dpn
      eta: 0.01,0.1,0.5,1.5,3,10,20
