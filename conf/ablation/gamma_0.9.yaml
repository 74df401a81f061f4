# @package _global_
# Ablation: a shorter horizon (γ = 0.9; ours 0.99, the paper gives none). With T = 30 and no
# termination, 0.99 makes values of ~ r/(1-γ) = 100× the step reward: a harder regression.
note: "ablation: learn.gamma=0.9"
learn:
  gamma: 0.9
