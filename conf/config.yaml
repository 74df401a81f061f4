# dpnlab train / sweep — the primary config of training (`dpnlab report` has conf/report.yaml,
# `dpnlab demo` conf/demo.yaml). Each default is stated once, here or in a config group: the
# paper's budget (η, I, M, T, E, N, U, L, K) in the task file, learn.update_every in the algo
# file, the store in tracking/store.yaml (dpnlab/config.py reads its dataclass defaults from these).
# Order matters: later entries override earlier ones (the task sets its paper table, an
# experiment preset overrides the task, its budget the preset, the command line everything).
defaults:
  - _self_
  - tracking: store   # tracking.uri, tracking.artifacts: shared with dpnlab report
  - algo: ddpn
  - task: reacher
  - init: none
  - line: null        # a figure's line = algo × init in one choice (conf/line/, for sweeps)
  - experiment: null
  - budget: paper     # paper | cpu: a preset's CPU-sized budget (conf/budget/<preset>/cpu.yaml)
  - hparams_search: null   # an Optuna search (conf/hparams_search/, hparams_search=tune_eta)
  - ablation: null    # one change at a time after the preset it changes (conf/ablation/, experiment=ablation_cpu)
  - debug: null       # a tiny budget after everything else (conf/debug/, debug=smoke)
  - override hydra/job_logging: dpnlab   # libraries' log lines to the job's log file, dpnlab's to the terminal

seed: 0
seeds: null           # a list, e.g. seeds=[0,1,2]: train these seeds together in one process (overrides seed)
# eta (η, inverse temperature of the KL-regularised update) and iterations (I): the task's table
device: auto          # auto | cpu | cuda | cuda:N | mps
threads: 2            # torch intra-op threads (use 1 per job when jobs run in parallel)
flush_denormal: true  # denormal floats (< 1.2e-38) flushed to zero on the CPU: Adam's moments of dead units
                      # decay into them and x86 is many times slower there (docs/performance.md); false: IEEE as is
resume: null          # a run dir or an MLflow run id (docs/usage.md, "Resume")
branch: null          # a checkpoint (file, run dir or MLflow run id): a NEW run from it with the command
                      # line's learn.*/algo.loss/algo.operator/iterations changes (docs/runaway.md)
keep_checkpoints: false  # true: also keep checkpoint-<i>.pt after each iteration i (branch= can start at any
                         # iteration; a reacher checkpoint at E=450: DPN 33 MB, DDPN 59 MB; docs/runaway.md)
note: null            # free text logged with the run (the *_cpu presets say what they scale down)

learn:
  # episodes M, steps T, memory E, target_updates N, epochs U, demo_samples L, init_updates K:
  # the task's table (conf/task/); update_every (step | episode | iteration): the algo's
  batch_size: 32
  gamma: 0.99         # (ours: the paper gives none)
  lr: 1.0e-4
  optimizer: adam     # adam | rmsprop
  loss_threshold: 0.0 # >0: stop a sub-problem early when an epoch's mean loss is below it
  eval_episodes: 1    # greedy episodes per iteration for eval/avg_reward
  diverge_above: 1.0e6  # |loss|, |P|/|Q| or Bellman error above this (or NaN/inf) stops the run as diverged
  precision: fp32     # fp32 | bf16 | auto: bf16 autocast for the updates' network passes (fp32 weights and signals)
  stack: auto         # auto | off | vmap | grouped: a group's updates in one stacked pass, or seed by seed (docs/usage.md)
  parallel_seeds: auto  # auto | n: seeds updated at once, one torch thread each (CPU, seed by seed; auto = min(S, threads))
  grad_clip: 0.0      # >0: clip each gradient step's total norm to this (a stabiliser to test; 0 = off)
  drop_last: false    # true: no step on an epoch's short last minibatch (450 = 14·32 + 2)
  eval_set: -1        # transitions in the task's fixed evaluation set for Fig. 7 (-1: learn.memory; 0: none)

tracking:             # uri, artifacts: conf/tracking/store.yaml
  experiment: null    # null = the task's experiment name
  checkpoint: true    # save the final checkpoint as an artifact

hydra:
  job:
    name: train
    chdir: false
  run:
    # -p<pid>: two commands started in one directory within the same second get a dir each
    dir: runs/hydra/${now:%Y-%m-%d}/${now:%H-%M-%S}-${task.name}-${algo.name}-${seed_tag:${seed},${seeds}}-p${pid:}
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d}/${now:%H-%M-%S}-p${pid:}
    subdir: ${hydra.job.num}-${algo.name}-eta${eta}-${seed_tag:${seed},${seeds}}
  callbacks:
    sweep_summary:
      _target_: dpnlab.commands.sweep.SweepSummary
    capture_warnings:   # warnings.warn -> the job's log file (dpnlab.logs)
      _target_: dpnlab.logs.CaptureWarnings

