# @package _global_
# fig11_tshirt at a CPU budget (`experiment=fig11_tshirt budget=cpu`, alias
# `experiment=fig11_tshirt_cpu`): U = 10 (paper: 30); kept: the paper's 80 demonstrations + 120
# samples (3 iterations of M=5, T=8) and 5 seeds. 28 min measured on 2 CPU cores (40 runs, the
# Sapphire-Rapids Xeon). Filed under the MLflow experiment fig11_tshirt_cpu.
note: "fig11_tshirt_cpu: 5 seeds, U=10 (paper: 3 runs, U=30); 80 demos + 120 samples as in the paper"
learn:
  epochs: 10
tracking:
  experiment: fig11_tshirt_cpu
