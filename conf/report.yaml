# dpnlab report / claims — their primary config (they are no Hydra job: dpnlab.commands.report
# composes this file, then applies the command line's report.*= and tracking.uri=/artifacts=).
defaults:
  - _self_
  - tracking: store

report:               # the selections below are ANDed
  experiment: null    # MLflow experiment name(s): report.experiment=a,b  (null = all but `reports`)
  sweep: null         # a sweep: its sweep_id tag or its parent run id
  filter: null        # an MLflow filter string, e.g. "params.eta = '0.1'"
  out: null           # null = runs/reports/<timestamp>/
  threshold: null     # train/avg_reward level for the summary's samples_to_threshold (null = NaN)
  by: null            # more group keys besides task/n_dof/algo/init/eta: report.by=learn.gamma,note
