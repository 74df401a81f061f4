# @package _global_
# DQN (Eq. 4): ε-greedy, global replay, one gradient step per env step, target copy every C steps.
# The paper gives none of these settings: they are ours (DESIGN.md).
algo:
  name: dqn
  family: dqn
  dueling: false
  loss: huber          # huber | mse
  epsilon_start: 1.0
  epsilon_end: 0.05
  epsilon_fraction: 0.5  # of the sample budget, linear decay
  target_every: null     # env steps between target copies; null = one iteration of samples, M·T
                         # (150 reacher and handkerchief, 40 t-shirt): a run of I iterations copies I times
  replay: 100000         # global replay size (capped by the run's sample budget)
learn:
  update_every: step     # `episode` trains DQN under DPN's Algorithm 1 schedule
