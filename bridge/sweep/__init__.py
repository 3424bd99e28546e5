"""``hilbridge sweep``: grids of runs on a process pool or a Dask cluster, resumable."""
