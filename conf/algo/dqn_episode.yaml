# @package _global_
# DQN under DPN's schedule (Algorithm 1): UpdatePNetwork(θ, θ⁻, D, N) over local memory D after
# every episode, N target updates of U epochs each, instead of one step per env step with a
# target copy every 150 steps. Beside `dqn` in the figure presets, it separates the effect of
# DPP's smooth update from the effect of the schedule (same N, U, D as DPN).
defaults:
  - dqn
algo:
  name: dqn_episode
learn:
  update_every: episode
