# @package _global_
# dueling_dqn under DPN's schedule in Table 1's reading of Algorithm 1: UpdatePNetwork(θ, θ⁻, D, N)
# once per iteration (N target updates of U epochs over D after the iteration's M episodes),
# with DPN's MSE loss: beside DPN/DDPN run with learn.update_every=iteration, only the target
# differs (the per-episode twin is dueling_dqn_episode).
defaults:
  - dueling_dqn_episode
algo:
  name: dueling_dqn_iteration
learn:
  update_every: iteration
