# @package _global_
# What `make train` runs: reacher 5-DOF, Dueling DPN, Table 1 values, a shorter budget and
# fewer epochs so that it ends in a few minutes on 2 CPU cores.
defaults:
  - override /algo: ddpn
  - override /task: reacher
iterations: 6
learn:
  epochs: 10
