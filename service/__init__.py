"""currents-service: kernel shape distances (currents, normal cycles, varifolds) on OpenCL.

Rooms, each importing only those below it (the README's Layout draws them):

    domain/      shapes, discrete representations, metric specs and bindings, errors
    formats/     files in and out, one format a module
    compute/     the OpenCL device and its one pair-sum primitive, the engine, matrices
    store/       SQLite: shapes, self-terms, jobs
    jobs/        job kinds, the runner and its backends
    api/, app    HTTP
    interfaces/  the CLI, the HTTP client (``service.Client``), this Python API, PyTorch
"""

__all__ = ["Client", "ServiceError", "distance", "matrix", "register"]


def __getattr__(name: str):
    # __version__ from the installed metadata, read on first use: importlib.metadata is slow
    # to import, and a one-shot CLI distance would pay for it
    if name == "__version__":
        from importlib import metadata

        try:
            version = metadata.version("currents-service")
        except metadata.PackageNotFoundError:  # a checkout that was never installed
            version = "0.0.0+unknown"
        globals()["__version__"] = version
        return version
    if name in ("Client", "ServiceError"):  # the HTTP client, imported on first use (httpx)
        from .interfaces import client

        return getattr(client, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def distance(source, target, metric, gradient: str = "source", device=None):
    """d^2 between two shapes (paths, trimesh meshes, (vertices, faces | edges) arrays, or
    Shapes) with its gradients and error bound, on the default device: see service.interfaces.python."""
    from .interfaces.python import distance as _distance

    return _distance(source, target, metric, gradient, device)


def matrix(shapes, metric, columns=None, device=None, with_bounds: bool = False):
    """Squared distances between shapes (as for ``distance``), (r, c): see service.interfaces.python."""
    from .interfaces.python import matrix as _matrix

    return _matrix(shapes, metric, columns, device, with_bounds)


def register(
    source, target, metric, deformation, noise_std=1.0, max_iterations=100, tolerance=1e-4, device=None, progress=None
):
    """Deform ``source`` onto ``target`` (LDDMM on control points, ``metric``'s d^2 as the
    data term, ``deformation`` {"lengthscale", ...}): see service.interfaces.python."""
    from .interfaces.python import register as _register

    return _register(source, target, metric, deformation, noise_std, max_iterations, tolerance, device, progress)
