# @package _global_
# DQN under DPN's schedule (Algorithm 1): UpdatePNetwork(θ, θ⁻, D, N) over local memory D after
# every episode, N target updates of U epochs each, instead of one step per env step with a
# target copy every M·T steps. Beside `dqn` in the figure presets, it separates the effect of
# DPP's smooth update from the effect of the schedule (same N, U, D as DPN).
defaults:
  - dqn
algo:
  name: dqn_episode
  loss: mse            # DPN's loss (Eq. 14), not DQN's huber: the target is the only difference left
learn:
  update_every: episode
