# @package _global_
# fig6_eta at a CPU budget (`experiment=fig6_eta budget=cpu`, alias `experiment=fig6_eta_cpu`):
# 900 samples (6 iterations; paper: 2400) and U = 3 (paper: 80); kept: the paper's η grid, both
# DPN and Dueling DPN, 5 seeds a line (trained together in one process per job). One job at a
# time with one torch thread: 14 jobs of 5 seeds (measured wall time in docs/experiment-log.md).
# Filed under the MLflow experiment fig6_eta_cpu, as its archive (docs/results/fig6_eta_cpu) is.
note: "fig6_eta_cpu: 900 samples (6 iterations), U=3 (paper: 2400 samples, U=80); the paper's η grid, 5 seeds"
threads: 1
iterations: 6
learn:
  epochs: 3
tracking:
  experiment: fig6_eta_cpu
