"""Agents: one module per algorithm family, each exposing ``Agent``.

``algo.family`` in ``conf/algo/<name>.yaml`` names the module, so adding an algorithm is one
module here plus one yaml there. ``algo.dueling`` picks the dueling head of the same family.
"""

from __future__ import annotations

import importlib


def agent_class(family: str):
    """The ``Agent`` class of ``dpnlab.agents.<family>``."""
    try:
        module = importlib.import_module(f"dpnlab.agents.{family}")
    except ModuleNotFoundError as err:
        raise ValueError(f"algo.family: no agent module dpnlab.agents.{family}") from err
    return module.Agent
