# @package _global_
# A preset's CPU-sized budget: `dpnlab sweep experiment=<preset> budget=cpu`. What it changes is
# the preset's own (conf/budget/<preset>/cpu.yaml: U, seeds, iterations, and the threads, note and
# MLflow experiment that go with them); a preset without that file refuses budget=cpu.
# Presets whose CPU twin changes more than the budget (fewer DOF or lines) keep a preset of their
# own: fig5_cpu, fig7_bellman_cpu, fig9_handkerchief_cpu.
