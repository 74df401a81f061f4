# dpnlab demo — its primary config: the training config (the task, learn.demo_samples L,
# learn.steps T and seed decide the demonstrations a run of it would use) and the demo's own keys.
defaults:
  - config
  - _self_

demo:
  mode: scripted      # scripted | human   (dpnlab demo mode=human)
  out: null           # null = runs/demos/<task>-<mode>-L<L>.npz  (dpnlab demo out=FILE)

hydra:
  run:                # its log (demo.log, .hydra/), named as a demo, not as a training run
    dir: runs/hydra/${now:%Y-%m-%d}/${now:%H-%M-%S}-demo-${task.name}-${demo.mode}
