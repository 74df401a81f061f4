# dpnlab's job logging (selected in conf/config.yaml): every record goes to the job's log file
# <output dir>/<job name>.log; the terminal shows dpnlab's own lines only (dpnlab.logs.TerminalFilter).
# More on the terminal: `dpnlab train -v ...` (all loggers, INFO) or hydra.verbose=true / hydra.verbose=[mlflow].
version: 1
formatters:
  simple:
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
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
# MLflow gives these loggers a stderr handler of their own and stops propagation (when it is
# imported before dpnlab could set MLFLOW_CONFIGURE_LOGGING=false): hand them back to the root.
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
