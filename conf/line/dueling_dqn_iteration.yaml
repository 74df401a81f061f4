# @package _global_
# One line of a figure: algo=dueling_dqn_iteration init=none (Table 1's reading of Algorithm 1).
defaults:
  - override /algo: dueling_dqn_iteration
  - override /init: none
