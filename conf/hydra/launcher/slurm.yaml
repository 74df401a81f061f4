# dpnlab's Slurm preset: `dpnlab sweep ... hydra/launcher=slurm` = hydra-submitit-launcher's
# `submitit_slurm` (pip install "dpnlab[cluster]") with defaults sized for one dpnlab job:
# one task, 2 CPUs, 8 GB, 4 h. Override any key on the command line, e.g.
#   dpnlab sweep experiment=fig6_eta hydra/launcher=slurm hydra.launcher.partition=cpu \
#     hydra.launcher.cpus_per_task=4 'threads=${hydra:launcher.cpus_per_task}' \
#     tracking.uri=http://trackhost:5000
# A preset cannot set the job's `threads` itself (conf/config.yaml is merged after the
# launcher): pass 'threads=${hydra:launcher.cpus_per_task}' (quoted) so that torch uses
# exactly the CPUs Slurm gave the job. All keys: `dpnlab train hydra/launcher=slurm --cfg hydra`.
# Logs: <sweep dir>/.submitit/<job id>/ (sbatch script, stdout, stderr) and each job's
# <sweep dir>/<job>/sweep.log; results in <sweep dir>/<job>/summary.json and MLflow.
defaults:
  - submitit_slurm
  - _self_

partition: null         # your cluster's CPU (or GPU) partition; null = the cluster default
timeout_min: 240        # wall-clock limit per job; Table 1 at full budget is ~1 h on 2 cores
cpus_per_task: 2        # torch intra-op threads per job (see `threads` above)
mem_gb: 8               # one reacher job needs < 2 GB; cloth tasks with rendering ~3 GB
tasks_per_node: 1       # one dpnlab job = one process
gpus_per_node: null     # e.g. 1 with device=cuda
array_parallelism: 64   # how many jobs of the array run at once
max_num_timeout: 0      # resubmissions after a timeout (keep 0: jobs do not resume by themselves)
