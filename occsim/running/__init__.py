"""Running a stage's tasks: on local processes (local), on a Dask cluster (cluster), and the one
sharded-stage runner (stage) that claims, runs, resumes and records convert, occlude and synth."""
