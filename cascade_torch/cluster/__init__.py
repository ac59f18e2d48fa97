"""Where the heavy work runs: this process (local) or a Dask cluster (`trainer.backend=dask`)."""
