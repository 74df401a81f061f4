# @package _global_
# fig5_cpu with the other reading of the reacher's start pose: the stretched arm along +x
# (tip at (1, 0), 0.317 from the target), where no single move raises the reward.
# Kept as the counterpart of the default +y reading (docs/tasks.md). ~12 min measured with one seed.
#   dpnlab sweep experiment=fig5_cpu_zero_x
defaults:
  - fig5_cpu
note: "fig5_cpu_zero_x: zero pose along +x; 5-DOF, 1 seed, U=3; 2400 samples"
task:
  zero_pose: "+x"
tracking:
  experiment: fig5_cpu_zero_x
hydra:
  sweeper:
    params:
      init: none
      algo: ddpn,dqn
