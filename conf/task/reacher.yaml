# @package _global_
# Paper Table 1: n-DOF manipulator reaching task (section 5.1).
# (a) the MDP lives in tasks/reacher.py; (b) the DPN parameters are set here.
# Keys under `task:` other than name/env_id/experiment are passed to the env constructor.
task:
  name: reacher
  env_id: dpnlab/Reacher-v0
  experiment: reacher-${task.n_dof}dof
  n_dof: 5
  zero_pose: "+y"   # direction of the stretched start pose (the paper leaves it open; docs/tasks.md)
  success_distance: 0.1  # info.is_success: tip within this L1 distance of the target (> 0); a tenth
                         # of the reach, 4 px; one-step greedy ends at 0.09 over T=30, the expert 0.26-0.32
eta: 1.0            # η
iterations: 16      # I: 16 x 5 x 30 = 2400 samples, the paper's budget
learn:
  episodes: 5       # M
  steps: 30         # T
  memory: 450       # E
  target_updates: 2 # N
  epochs: 80        # U
  demo_samples: 300 # L
  init_updates: 20  # K
