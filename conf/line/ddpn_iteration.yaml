# @package _global_
# One line of a figure: algo=ddpn init=none under Table 1's reading of Algorithm 1 (N = 2 target
# updates per iteration, "learn.update_every=iteration"), not the text's per-episode one.
defaults:
  - override /algo: ddpn
  - override /init: none
learn:
  update_every: iteration
