# @package _global_
# Ablation: a 10× larger Adam step (1e-3; ours 1e-4). With U cut from 80 to a few epochs,
# fewer gradient steps per target update may need larger ones.
note: "ablation: learn.lr=1e-3"
learn:
  lr: 1.0e-3
