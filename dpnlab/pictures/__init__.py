"""Pictures of episodes: rollout strips, annotated frames, GIFs and Grad-CAM maps. Pure
drawing on frames; ``dpnlab rollout``/``gradcam`` and the training phases share it."""
