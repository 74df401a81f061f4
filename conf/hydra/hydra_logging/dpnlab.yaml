# dpnlab's Hydra logging (selected by the dpnlab command: hydra/hydra_logging=dpnlab): what is
# logged outside a job, i.e. Hydra's own lines and, in a sweep, everything before, between and
# after its jobs (the sweep's parent run on a fresh store: alembic's migrations; optuna's
# storage: "Context impl SQLiteImpl.", "Will assume non-transactional DDL."). As in the job
# logging (job_logging/dpnlab.yaml): the terminal shows dpnlab's and Hydra's own lines
# (dpnlab.logs.TerminalFilter), every record goes to <sweep dir>/multirun.log
# (dpnlab.logs.MultirunLogFile: a single run has no such file, its job's log starts with the job).
# More on the terminal: `dpnlab sweep -v ...` or hydra.verbose=true / hydra.verbose=[alembic].
version: 1
formatters:
  simple:
    format: '[%(asctime)s][HYDRA] %(message)s'
  file:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
filters:
  terminal:
    '()': dpnlab.logs.TerminalFilter
    everything: false
    verbose: ${hydra.verbose}
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
    filters: [terminal]
  file:
    '()': dpnlab.logs.MultirunLogFile
    formatter: file
    filename: ${hydra.sweep.dir}/multirun.log
    mode: ${hydra.mode}
root:
  level: INFO
  handlers: [console, file]
# as in job_logging/dpnlab.yaml: MLflow's and optuna's own handlers would write to the terminal
loggers:
  mlflow:
    level: INFO
    handlers: []
    propagate: true
  alembic:
    level: INFO
    handlers: []
    propagate: true
  sqlalchemy.engine:
    level: WARNING
    handlers: []
    propagate: true
  optuna:
    level: INFO
    handlers: []
    propagate: true
disable_existing_loggers: false
