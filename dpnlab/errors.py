"""The exceptions that cross layers: each names one way a run or a command ends early.

The lowest layer of dpnlab (it imports nothing of ours), so any module may raise or catch them;
the modules that own the situation re-export theirs (``dpnlab.config.ConfigError``,
``dpnlab.metrics.Diverged``, ``dpnlab.demos.DemoError``, ``dpnlab.commands.guard.RunBusy``).
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A user-facing, one-line configuration problem (the CLI exits with code 2)."""


class Diverged(RuntimeError):
    """Learning blew up: NaN/inf or exploding values. Carries the reason for the run's tag."""

    def __init__(self, reason: str, iteration: int | None = None):
        super().__init__(reason)
        self.reason, self.iteration = reason, iteration


class DemoError(ValueError):
    """A demonstration file that cannot be used; one line naming the file."""


class RunBusy(Exception):
    """The run dir is held by a live process."""


class InputError(Exception):
    """A problem with the user's input: one line, exit code 2, nothing written."""
