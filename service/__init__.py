"""currents-service: kernel shape distances (currents, normal cycles, varifolds) on OpenCL.

Layers, each importing only those below it:

    domain/    shapes, readers and writers, discrete representations, metric specs, errors
    compute/   the OpenCL device and its one pair-sum primitive, the engine, matrices
    store, jobs, cluster, api/, app, cli    the service: storage, the job runner, HTTP, CLI
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("currents-service")
except _metadata.PackageNotFoundError:  # a checkout that was never installed
    __version__ = "0.0.0+unknown"
