"""Which log lines reach the terminal: dpnlab's own; libraries' go to the job's log file.

MLflow ("Creating initial MLflow database tables...", alembic's migration lines), urllib3,
matplotlib and Python warnings would otherwise interleave with the progress display. The
Hydra job logging config ``conf/hydra/job_logging/dpnlab.yaml`` sends every record to the
job's log file (``<output dir>/<job name>.log``) and puts :class:`TerminalFilter` on the
console handler; :class:`CaptureWarnings` (a Hydra callback) turns ``warnings.warn`` into
log records of ``py.warnings``, so that they land in the file too.

Outside a job, Hydra's own logging config applies (``conf/hydra/hydra_logging/dpnlab.yaml``,
which the dpnlab command selects): the same filter on the terminal, and in a sweep every record
of the sweep itself (its parent run on a fresh store: alembic's migrations; optuna's storage)
in ``<sweep dir>/multirun.log`` (:class:`MultirunLogFile`).

``dpnlab train -v`` (``++hydra.job_logging.filters.terminal.everything=true``, and the same for
``hydra_logging``) or Hydra's own ``hydra.verbose=true`` / ``hydra.verbose=[mlflow]`` show the
libraries' lines again.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

#: loggers whose lines are dpnlab's own display: the learner, the envs, Hydra's launcher lines
#: ("Launching 3 jobs locally", "#0 : eta=0.1") and its sweepers' results ("Best parameters")
OWN = ("dpnlab", "dpnlab_tasks", "hydra", "hydra_plugins", "__main__")


def _under(name: str, prefixes: Sequence[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


class TerminalFilter(logging.Filter):
    """Pass dpnlab's own records (:data:`OWN`); everything with ``everything`` or
    ``verbose=True``; also the loggers named by ``verbose`` (Hydra's ``hydra.verbose``: a
    name or a list of names, which Hydra also sets to DEBUG)."""

    def __init__(self, everything: bool = False, verbose: bool | str | Sequence[str] | None = False):
        super().__init__()
        self.everything = bool(everything) or verbose is True
        if isinstance(verbose, str):
            extra: tuple[str, ...] = (verbose,)
        elif isinstance(verbose, Sequence):
            extra = tuple(str(v) for v in verbose)
        else:
            extra = ()
        self.prefixes = OWN + extra

    def filter(self, record: logging.LogRecord) -> bool:
        return self.everything or _under(record.name, self.prefixes)


class MultirunLogFile(logging.Handler):
    """Hydra logging's file handler: in a multirun (``mode`` MULTIRUN) every record goes to
    ``filename`` (``<sweep dir>/multirun.log``), opened at the first record, its folder made
    then (the sweep's first lines come before Hydra makes the sweep dir). In a single run
    (``mode`` RUN) records are dropped: only Hydra's own few lines come before the job, and the
    job's log file takes everything from its start on (a file here would be a dir of its own)."""

    def __init__(self, filename: str, mode: Any = "MULTIRUN"):
        super().__init__()
        self.filename = str(filename)
        self.multirun = str(getattr(mode, "name", mode)).upper().endswith("MULTIRUN")
        self._file: logging.FileHandler | None = None

    def emit(self, record: logging.LogRecord) -> None:
        if not self.multirun:
            return
        try:
            if self._file is None:
                Path(self.filename).parent.mkdir(parents=True, exist_ok=True)
                self._file = logging.FileHandler(self.filename, encoding="utf-8")
            self._file.setFormatter(self.formatter)
            self._file.emit(record)
        except Exception:
            self.handleError(record)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        super().close()


class CaptureWarnings(Callback):
    """Hydra callback: from the job's start on, ``warnings.warn`` goes through logging
    (logger ``py.warnings``), i.e. to the job's log file instead of the terminal.
    Runs after Hydra has applied the job logging config."""

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        logging.captureWarnings(True)
