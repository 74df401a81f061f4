"""Agents: one module per algorithm family, each exposing ``Agent``.

``algo.family`` in ``conf/algo/<name>.yaml`` names the module, so adding an algorithm is one
module here plus one yaml there. ``algo.dueling`` picks the dueling head of the same family.
"""

from __future__ import annotations

import importlib

from dpnlab.errors import ConfigError


def agent_class(family: str):
    """The ``Agent`` class of ``dpnlab.agents.<family>``, or of the module ``family`` when it is
    a module name (an algorithm kept outside dpnlab, with its yaml on ``hydra.searchpath``)."""
    for name in (f"dpnlab.agents.{family}", family):
        try:
            return importlib.import_module(name).Agent
        except ModuleNotFoundError as err:
            if err.name not in (name, name.rpartition(".")[0] or name):
                raise  # the module exists but one of its own imports is missing
    raise ConfigError(f"algo.family: no agent module dpnlab.agents.{family} or {family}")
