# The MLflow store, for training and for `dpnlab report` / `claims` alike (conf/config.yaml and
# conf/report.yaml both take it from here).
uri: null           # null = sqlite:///<abs>/runs/mlflow.db ; or http://host:port
artifacts: null     # null = <abs>/runs/artifacts (only used with the embedded store)
