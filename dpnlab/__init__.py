"""dpnlab: Deep P-Network and Dueling DPN beside DQN, as an experiment manager.

Importing dpnlab sets ``OMP_WAIT_POLICY=PASSIVE`` unless the user chose a policy (and before
torch loads OpenMP): with the default spin-waiting, two jobs sharing cores slow each other
down badly — measured here, a DDPN gradient step took 1,096 ms next to one other job with
spinning threads and 199 ms with passive ones (docs/performance.md).

It also sets ``MLFLOW_CONFIGURE_LOGGING=false`` (unless set): MLflow would give its loggers a
stderr handler of their own at import, and its INFO lines ("Creating initial MLflow database
tables...") would cut through the progress display; dpnlab's job logging sends them to the
job's log file instead (:mod:`dpnlab.logs`).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MLFLOW_CONFIGURE_LOGGING", "false")
