# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# One change at a time from Dueling DPN on the 5-DOF reacher, to tell an implementation
# fault from a budget effect. 13 min measured on 2 CPU cores (6 runs, the Sapphire-Rapids Xeon).
# (conf/ablation/ has more variants, e.g. loss_threshold: add them to the list.)
#   dpnlab sweep experiment=ablation_cpu
#   dpnlab report report.experiment=ablation_cpu report.by=note
# Each run: 1 seed, 6 iterations = 900 samples, U = 3 unless the variant changes it (the
# `none` run is the fig6_eta_cpu Dueling DPN run at η = 1, repeated here as the baseline).
# The paper's values stay the defaults; a variant that reproduces a trend the defaults do not
# gets a preset of its own, named for what it changes.
defaults:
  - override /task: reacher
  - override /algo: ddpn
  - override /hydra/launcher: joblib
threads: 1
iterations: 6
learn:
  epochs: 3
tracking:
  experiment: ablation_cpu
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      ablation: epochs_10,none,gamma_0.9,lr_1e-3,demo_default,demo_good
