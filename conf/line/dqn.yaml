# @package _global_
# One line of a figure: algo=dqn init=none (a sweep over `line` crosses algorithms with inits
# where not every pair exists: supervised needs demonstrations, random has no use for them).
defaults:
  - override /algo: dqn
  - override /init: none
