# @package _global_
# A run of a few seconds: for tests and first tries. Same code path as a real run.
#   dpnlab train debug=smoke              (after any preset: experiment=fig5_cpu debug=smoke)
# Its runs are filed under the MLflow experiment `smoke`, whatever the task.
iterations: 2
learn:
  episodes: 2
  steps: 5
  memory: 40
  epochs: 2
  target_updates: 1
  demo_samples: 20
  init_updates: 1
  batch_size: 8
task:
  experiment: smoke
