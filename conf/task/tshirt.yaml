# @package _global_
# Paper Table 3: folding a t-shirt (section 6.2, Algorithm 3), rebuilt in MuJoCo (tasks/cloth).
# (a) the MDP lives in tasks/cloth/tshirt.py; (b) the DPN parameters are set here.
# Keys under `task:` other than name/env_id/experiment are passed to the env constructor.
task:
  name: tshirt
  env_id: dpnlab/TShirt-v0
  experiment: tshirt
  reward_source: image   # image: markers by colour segmentation; state: same from vertices
  perturbation: 0.0      # random initial pose (0..1: up to 3 cm and 15 deg); 0 = the paper's setting
  marker_faces: both     # both faces carry the markers; front: only the face up at start
  marker_min_pixels: 3   # a marker is visible with at least this many pixels of its colour
  demo_noise: 0.2        # scripted demonstrator: share of random actions (init=demo)
  stiffness: 20000.0     # Young's modulus of the bending elasticity, Pa
  friction: 0.8          # cloth-cloth and cloth-table friction
  render_size: 336       # rgb_array frames for people
  # outcome in info (no key here): fold_stage 0-3 (sleeve, sleeve, hem, in order), is_success = folded
eta: 1.0            # η
iterations: 3       # I: 5 x 8 x 3 = 120 samples, about the paper's 112
learn:
  episodes: 5       # M
  steps: 8          # T
  memory: 120       # E
  target_updates: 2 # N
  epochs: 30        # U
  demo_samples: 80  # L
  init_updates: 5   # K
