"""Reports and claims: aggregation of runs and metrics, the report figures, the paper's claims
and their verdict rules and statistics, the generated results page. No MLflow here: what is
aggregated arrives as pandas tables (``dpnlab report`` reads the store and hands them over)."""
