# @package _global_
# Ablation: the default demonstrator (expert action with probability 0.5), for demo_good.
note: "ablation: init=demo (demo_expert_prob=0.5)"
defaults:
  - override /init: demo
