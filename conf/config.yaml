# dpnlab — top-level config. Defaults live here and in the config groups, nowhere else.
# Order matters: later entries override earlier ones (the task sets its paper table,
# an experiment preset overrides the task, the command line overrides everything).
defaults:
  - _self_
  - algo: ddpn
  - task: reacher
  - init: none
  - line: null        # a figure's line = algo × init in one choice (conf/line/, for sweeps)
  - experiment: null
  - ablation: null    # one change at a time after the preset it changes (conf/ablation/, experiment=ablation_cpu)
  - override hydra/job_logging: dpnlab   # libraries' log lines to the job's log file, dpnlab's to the terminal

seed: 0
seeds: null           # a list, e.g. seeds=[0,1,2]: train these seeds together in one process (overrides seed)
eta: 1.0              # η, inverse temperature of the KL-regularised update (the task sets the paper's value)
iterations: 16        # I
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
  episodes: 5         # M   episodes per iteration
  steps: 30           # T   steps per episode (episodes end by truncation)
  memory: 450         # E   local memory D (FIFO, newest E transitions)
  target_updates: 2   # N   target-network updates per UpdatePNetwork
  epochs: 80          # U   epochs over D per target update
  demo_samples: 300   # L   demonstration transitions for init=demo
  init_updates: 20    # K   target updates at initialisation (Algorithm 2)
  batch_size: 32
  gamma: 0.99         # (ours: the paper gives none)
  lr: 1.0e-4
  optimizer: adam     # adam | rmsprop
  loss_threshold: 0.0 # >0: stop a sub-problem early when an epoch's mean loss is below it
  update_every: episode  # step | episode | iteration   (algo sets its own default)
  eval_episodes: 1    # greedy episodes per iteration for eval/avg_reward
  diverge_above: 1.0e6  # |loss|, |P|/|Q| or Bellman error above this (or NaN/inf) stops the run as diverged
  precision: fp32     # fp32 | bf16 | auto: bf16 autocast for the updates' network passes (fp32 weights and signals)
  stack: auto         # auto | off | vmap | grouped: a group's updates in one stacked pass, or seed by seed (docs/usage.md)
  parallel_seeds: auto  # auto | n: seeds updated at once, one torch thread each (CPU, seed by seed; auto = min(S, threads))
  grad_clip: 0.0      # >0: clip each gradient step's total norm to this (a stabiliser to test; 0 = off)
  drop_last: false    # true: no step on an epoch's short last minibatch (450 = 14·32 + 2)
  eval_set: -1        # transitions in the task's fixed evaluation set for Fig. 7 (-1: learn.memory; 0: none)

tracking:
  uri: null           # null = sqlite:///<abs>/runs/mlflow.db ; or http://host:port
  experiment: null    # null = the task's experiment name
  artifacts: null     # null = <abs>/runs/artifacts (only used with the embedded store)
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

demo:
  mode: scripted      # scripted | human   (dpnlab demo)
  out: null           # default runs/demos/<task>-<mode>-L<L>.npz

report:               # dpnlab report (ignored by train); the selections below are ANDed
  experiment: null    # MLflow experiment name(s): report.experiment=a,b  (null = all but `reports`)
  sweep: null         # a sweep: its sweep_id tag or its parent run id
  filter: null        # an MLflow filter string, e.g. "params.eta = '0.1'"
  out: null           # null = runs/reports/<timestamp>/
  threshold: null     # train/avg_reward level for the summary's samples_to_threshold (null = NaN)
  by: null            # more group keys besides task/n_dof/algo/init/eta: report.by=learn.gamma,note
