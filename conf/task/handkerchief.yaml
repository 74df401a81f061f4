# @package _global_
# Paper Table 2: flipping a handkerchief (section 6.1), rebuilt in MuJoCo (tasks/cloth).
# (a) the MDP lives in tasks/cloth/handkerchief.py; (b) the DPN parameters are set here.
# Keys under `task:` other than name/env_id/experiment are passed to the env constructor.
task:
  name: handkerchief
  env_id: dpnlab/Handkerchief-v0
  experiment: handkerchief
  reward_source: image   # image: red pixels / all pixels of the 84x84 frame; state: same from vertices
  perturbation: 0.0      # random initial pose (0..1: up to 3 cm and 15 deg); 0 = the paper's setting
  cloth_size: 0.3        # side of the square cloth, m
  vertex_count: 11       # vertices per side
  stiffness: 20000.0     # Young's modulus of the bending elasticity, Pa
  friction: 0.8          # cloth-cloth and cloth-table friction
  render_size: 336       # rgb_array frames for people
  success_flipped: 0.8   # info.is_success: flipped (red share of the start's cloth area) >= this, in (0, 1]; the paper's ~80 %
eta: 1.0            # η
iterations: 16      # I: 16 x 5 x 30 = 2400 samples, the paper's budget
learn:
  episodes: 5       # M
  steps: 30         # T
  memory: 450       # E
  target_updates: 2 # N
  epochs: 40        # U
  demo_samples: 300 # L
  init_updates: 20  # K
