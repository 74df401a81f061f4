"""A DPN agent that fails on purpose, for the fault-isolation tests (kept outside dpnlab,
loaded as ``algo.family=faulty_agent`` with this folder on PYTHONPATH):
seed 1 raises in its first update, seed 2 kills its own process with SIGKILL."""

import os
import signal

from dpnlab.agents import dpn


class Agent(dpn.Agent):
    def __init__(self, cfg, *args, **kwargs):
        super().__init__(cfg, *args, **kwargs)
        self.seed = cfg.seed

    def update(self, memory, n_updates, precompute=True):
        if self.seed == 1:
            raise RuntimeError("injected fault")
        if self.seed == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().update(memory, n_updates, precompute)
