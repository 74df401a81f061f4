# @package _global_
# Ablation: a better demonstrator for the prior-policy initialisation (reacher: the scripted
# expert's action with probability 0.9 instead of 0.5).
note: "ablation: init=demo task.demo_expert_prob=0.9"
defaults:
  - override /init: demo
task:
  demo_expert_prob: 0.9
