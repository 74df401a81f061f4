"""Hyper-parameter search with ``hydra-optuna-sweeper``: what dpnlab adds to the plugin.

``dpnlab sweep hparams_search=tune_eta`` (``conf/hparams_search/tune_eta.yaml``; ``experiment=tune_eta``
is its alias) runs Optuna's TPE over η; each trial is one ordinary dpnlab job (an MLflow child run of
the sweep's parent run).
Three small adapters make the plugin work here:

* :class:`JobResult`: the sweeper reads a job's objective as ``float(return value)``; the job
  function returns its summary dict, so the summary is a dict that converts to the final
  ``train/avg_reward``. A job that did not finish (diverged, failed, invalid) raises
  ``ValueError`` there instead of returning NaN: the plugin then tells Optuna ``FAIL`` with no
  value (its own path for a bad return value), so the trial is FAILED in the study and the
  study goes on. (A NaN made the plugin call ``tell(COMPLETE, nan)``, which raises, then
  ``tell(FAIL, values=[nan])``, which raises again, uncaught: the whole study ended with a
  traceback and the trial stayed RUNNING in the storage for good.)
  Every other reader of the summary (the sweep table, tests) still sees a plain dict.
* :func:`guard_sweeper` (installed by :func:`optuna_storage`): the plugin's ``sweep`` wrapped
  so that a study that is stopped (Ctrl-C, SIGTERM, an error) marks the trials it asked for
  and never told FAILED, instead of leaving them RUNNING, and so that a study none of whose
  trials finished ends with one line, not a traceback from ``study.best_trial``.
* :func:`optuna_storage`: hydra-optuna-sweeper 1.3 (the release for hydra-core 1.3) pins
  optuna < 3, whose sqlite storage stamps its alembic schema version on a connection that
  SQLAlchemy 2 (required by MLflow 3) never commits; a fresh ``sqlite:///`` file then fails
  with a bare ``AssertionError``. This builds the schema and commits the stamp first, then
  returns optuna's own ``RDBStorage`` (so a study in ``runs/optuna.db`` resumes by its name).
"""

from __future__ import annotations

import functools
import logging
import math
from pathlib import Path
from typing import Any

log = logging.getLogger("dpnlab")

#: the summary key Optuna optimises (the paper's learning curve, at the end of the run)
OBJECTIVE = "train/avg_reward"


class JobResult(dict):
    """A job's summary dict whose ``float()`` is the objective :data:`OBJECTIVE`.

    ``float()`` of a job that did not finish, or whose objective is not a finite number, raises
    ``ValueError``: hydra-optuna-sweeper then marks the trial FAILED (see the module docstring).
    ``format()`` (what the plugin's warning prints) is one short line, not the whole dict."""

    def _problem(self) -> str | None:
        status = self.get("status", "finished")
        if status != "finished":
            return f"the trial's job {status}" + (f": {self['error']}" if self.get("error") else "")
        try:
            value = float(self.get(OBJECTIVE, math.nan))
        except (TypeError, ValueError):
            value = math.nan
        return None if math.isfinite(value) else f"the trial's job finished with {OBJECTIVE}={value}"

    def __float__(self) -> float:
        problem = self._problem()
        if problem is not None:
            raise ValueError(problem)
        return float(self[OBJECTIVE])

    def __format__(self, spec: str) -> str:
        problem = self._problem()
        return problem if problem is not None and not spec else super().__format__(spec)


def optuna_storage(url: str) -> Any:
    """``optuna.storages.RDBStorage(url)`` with the schema version committed (see the module
    docstring); the parent folder of a ``sqlite:///`` file is created. The storage remembers the
    trials it created (:class:`_Storage`), and the plugin's sweep is guarded (:func:`guard_sweeper`)."""
    import alembic.migration
    import sqlalchemy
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
    guard_sweeper()
    import optuna  # its own stderr handler (the coloured "A new study created" line): to the log file
    optuna.logging.disable_default_handler()
    optuna.logging.enable_propagation()
    return _storage_class()(url)


@functools.lru_cache(maxsize=1)
def _storage_class() -> type:
    from optuna.storages import RDBStorage

    class _Storage(RDBStorage):
        """optuna's RDBStorage that keeps the ids of the trials it created: this process's trials,
        the ones a stopped study has to end (another process's trials of the same study are not)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.created: list[int] = []

        def _create_new_trial(self, study_id: int, template_trial: Any = None) -> Any:
            # the one both create_new_trial and optuna's _CachedStorage (the study's wrapper) call
            frozen = super()._create_new_trial(study_id, template_trial)
            self.created.append(frozen._trial_id)
            return frozen

    return _Storage


def fail_unfinished_trials(storage: Any) -> list[int]:
    """Mark FAILED the trials this process created in ``storage`` that are still RUNNING (asked,
    never told: their job was stopped). Returns their numbers."""
    from optuna.trial import TrialState
    failed = []
    for trial_id in getattr(storage, "created", []):
        try:
            if storage.get_trial(trial_id).state == TrialState.RUNNING:
                storage.set_trial_state(trial_id, TrialState.FAIL)
                failed.append(storage.get_trial_number_from_id(trial_id))
        except Exception as err:   # the storage may be gone with the interrupt: say so, go on
            log.warning("optuna trial %s could not be marked FAILED: %s", trial_id, err)
    return failed


def _completed(impl: Any) -> int | None:
    """How many COMPLETE trials the sweeper's study has (None when it cannot be read)."""
    import optuna
    from optuna.trial import TrialState
    try:
        study = optuna.load_study(study_name=impl.study_name, storage=impl.storage)
        return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    except Exception:
        return None


def guard_sweeper() -> None:
    """Wrap ``OptunaSweeperImpl.sweep`` of hydra-optuna-sweeper 1.3 (once):

    * a study that stops part-way (KeyboardInterrupt from Ctrl-C/SIGTERM, any error) first marks
      its asked, untold trials FAILED (:func:`fail_unfinished_trials`), then goes on stopping;
    * a study with no finished trial at the end (every trial FAILED) logs one line and writes no
      ``optimization_results.yaml``; the plugin would raise from ``study.best_trial``;
    * ``n_trials < 1`` is one line (``dpnlab sweep`` refuses it before it starts, exit 2).
    """
    from hydra_plugins.hydra_optuna_sweeper import _impl
    cls = _impl.OptunaSweeperImpl
    if getattr(cls.sweep, "_dpnlab_guarded", False):
        return
    plain = cls.sweep

    @functools.wraps(plain)
    def sweep(self: Any, arguments: list[str]) -> None:
        if self.n_trials < 1:
            log.error("hydra.sweeper.n_trials: must be >= 1, got %s: no trial to run", self.n_trials)
            return None
        try:
            return plain(self, arguments)
        except BaseException as err:
            stuck = fail_unfinished_trials(self.storage)
            if (isinstance(err, ValueError) and not stuck and len(getattr(self.storage, "created", [])) >= self.n_trials
                    and _completed(self) == 0):
                # every trial ran and was told, none finished: it was study.best_trial that raised
                log.warning("study %s: no trial finished (each is FAILED in the study): no best parameters, "
                            "no optimization_results.yaml", self.study_name)
                return None
            if stuck:
                log.warning("study %s stopped: trial(s) %s marked FAILED", self.study_name, ", ".join(map(str, stuck)))
            raise

    sweep._dpnlab_guarded = True   # type: ignore[attr-defined]
    cls.sweep = sweep
