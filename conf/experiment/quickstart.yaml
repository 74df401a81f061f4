# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# What `make train` runs: reacher 5-DOF, Dueling DPN, Table 1 values, a shorter budget and
# fewer epochs so that it ends in a few minutes on 2 CPU cores.
defaults:
  - override /algo: ddpn
  - override /task: reacher
iterations: 6
learn:
  epochs: 10
