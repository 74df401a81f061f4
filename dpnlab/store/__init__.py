"""The store: MLflow tracking, a run found by id, dir or file, archives of runs as files, and
the stops held out of store calls. The only package (with the commands) that talks to MLflow."""
