# @package _global_
# The paper's budget (I, U, seeds as its tables and figures state them): what the task files and
# the presets set, so nothing to change. `budget=cpu` is the CPU-sized one.
