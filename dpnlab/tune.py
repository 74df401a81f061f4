"""Hyper-parameter search with ``hydra-optuna-sweeper``: what dpnlab adds to the plugin.

``dpnlab sweep experiment=tune_eta`` (``conf/experiment/tune_eta.yaml``) runs Optuna's TPE over
η; each trial is one ordinary dpnlab job (an MLflow child run of the sweep's parent run).
Two small adapters make the plugin work here:

* :class:`JobResult`: the sweeper reads a job's objective as ``float(return value)``; the job
  function returns its summary dict, so the summary is a dict that converts to the final
  ``train/avg_reward`` (NaN for a job that did not finish: Optuna then marks the trial FAILED).
  Every other reader of the summary (the sweep table, tests) still sees a plain dict.
* :func:`optuna_storage`: hydra-optuna-sweeper 1.3 (the release for hydra-core 1.3) pins
  optuna < 3, whose sqlite storage stamps its alembic schema version on a connection that
  SQLAlchemy 2 (required by MLflow 3) never commits; a fresh ``sqlite:///`` file then fails
  with a bare ``AssertionError``. This builds the schema and commits the stamp first, then
  returns optuna's own ``RDBStorage`` (so a study in ``runs/optuna.db`` resumes by its name).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

#: the summary key Optuna optimises (the paper's learning curve, at the end of the run)
OBJECTIVE = "train/avg_reward"


class JobResult(dict):
    """A job's summary dict whose ``float()`` is the objective :data:`OBJECTIVE`."""

    def __float__(self) -> float:
        value = self.get(OBJECTIVE, math.nan)
        try:
            return float(value) if self.get("status", "finished") == "finished" else math.nan
        except (TypeError, ValueError):
            return math.nan


def optuna_storage(url: str) -> Any:
    """``optuna.storages.RDBStorage(url)`` with the schema version committed (see the module
    docstring); the parent folder of a ``sqlite:///`` file is created."""
    import alembic.migration
    import sqlalchemy
    from optuna.storages import RDBStorage
    from optuna.storages._rdb import models
    from optuna.storages._rdb.storage import _VersionManager

    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = sqlalchemy.create_engine(url)
    try:
        models.BaseModel.metadata.create_all(engine)
        versions = _VersionManager.__new__(_VersionManager)   # only for its alembic script
        versions.url, versions.engine = url, engine
        script = versions._create_alembic_script()
        with engine.begin() as conn:   # begin(): committed on exit, unlike optuna's own stamp
            context = alembic.migration.MigrationContext.configure(conn)
            if context.get_current_revision() is None:
                context.stamp(script, script.get_current_head())
    finally:
        engine.dispose()
    return RDBStorage(url)
