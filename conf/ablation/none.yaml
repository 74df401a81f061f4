# @package _global_
# Ablation baseline: the preset's settings unchanged (the paper's values with the *_cpu budget).
note: "ablation: none (baseline)"
