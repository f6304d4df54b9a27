"""Sweeps: many independent runs (convergence domains, Monte Carlo, benchmark matrices) on Dask
distributed, one row per run in a Parquet or CSV table (``usvs sweep``)."""
