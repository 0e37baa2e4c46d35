"""`offboard sweep SPEC.yaml`: grid or random sweeps over laws, gains, camera (noise, dropout, field
of view), disturbances and formations, on local processes or a Dask cluster; results in Parquet.

spec.py (file -> SweepSpec -> runs), camera.py (the measurement model), task.py (a batch of runs ->
metrics), run.py (local / Dask execution), report.py (Parquet, figures), cli.py. See docs/sweeps.md.
The paper's random-formation sweep of `offboard reproduce` is a different module, offboard/offline/sweep.py.
"""
