"""Work that outlives a request: ``kinds`` (what each kind of job holds), ``runner`` (runs
them on background threads, persisting every tile), its backends (``cluster``: Dask; in
process: ``compute.matrix``), and ``distances`` (one distance through the store's cache)."""
