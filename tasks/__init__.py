"""Gymnasium environments of dpnlab: numpy and mujoco only, never torch.

Importing this package registers the environment ids. ``dpnlab`` imports ``tasks``;
``tasks`` never imports ``dpnlab`` (one import direction).

Every env class offers, besides the gymnasium API:

* ``demo_action(rng: numpy.random.Generator) -> int`` — the task's scripted
  *non-expert* demonstrator (noticeably better than random, clearly worse than good);
* ``action_meaning(a: int) -> str`` — a human-readable description of action ``a``.
"""

from gymnasium.envs.registration import register

register(id="dpnlab/Reacher-v0", entry_point="dpnlab_tasks.reacher:ReacherEnv")
register(id="dpnlab/Handkerchief-v0", entry_point="dpnlab_tasks.cloth.handkerchief:HandkerchiefEnv")
register(id="dpnlab/TShirt-v0", entry_point="dpnlab_tasks.cloth.tshirt:TShirtEnv")
