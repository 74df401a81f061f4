# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 9 sized for a laptop: 17 min measured on 2 CPU cores (6 runs, the Sapphire-Rapids
# Xeon; the cloth simulation is most of it: ~0.3 s per pick-and-drop).
#   dpnlab sweep experiment=fig9_handkerchief_cpu
# Scaled down from `fig9_handkerchief`: 1 seed (paper: 3 runs), 6 iterations = 900 samples
# (paper: 2400), U = 5 (paper: 40). Per-step Dueling DQN only (the *_episode schedule is in
# the full preset). `line` pairs algo with init: supervised needs demos, random none.
defaults:
  - override /task: handkerchief
  - override /hydra/launcher: joblib
note: "fig9_handkerchief_cpu: 1 seed, 900 samples (6 iterations), U=5 (paper: 2400 samples, U=40)"
threads: 1
iterations: 6
learn:
  epochs: 5
tracking:
  experiment: fig9_handkerchief_cpu
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      line: ddpn_demo,dueling_dqn_demo,ddpn,dueling_dqn,supervised,random
