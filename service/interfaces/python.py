"""The in-process Python API behind ``service.distance``, ``service.matrix`` and
``service.register``: shapes given
as paths, trimesh meshes, ``(vertices, faces | edges)`` arrays or ``Shape`` objects, the
process's default OpenCL device unless one is given."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..compute import engine
from ..compute.device import Device, default_device
from ..compute.matrix import compute_matrix
from ..domain.shapes import Shape, from_arrays, from_points
from ..formats.readers import read_shape


def as_shape(obj) -> Shape:
    """A Shape from a path, a trimesh mesh, (vertices, cells) arrays, a point set as
    (points (n, d), weights (n,)) or points (n, d) alone (unit weights), or a Shape."""
    if isinstance(obj, Shape):
        return obj
    if isinstance(obj, (str, Path)):
        return read_shape(obj)
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        return from_arrays(np.asarray(obj.vertices), faces=np.asarray(obj.faces))
    if isinstance(obj, np.ndarray):
        return from_points(obj)
    vertices, cells = obj
    cells = np.asarray(cells)
    if cells.ndim == 1:
        return from_points(vertices, cells)
    if cells.ndim == 2 and cells.shape[1] == 2:
        return from_arrays(vertices, edges=cells)
    return from_arrays(vertices, faces=cells)


def distance(source, target, metric, gradient: str = "source", device: Device | None = None):
    """``engine.DistanceResult`` of d^2(source, target): squared_distance, error_bound,
    source_gradient (n, d), ..."""
    return engine.squared_distance(
        as_shape(source), as_shape(target), metric, gradient=gradient, device=device or default_device()
    )


def matrix(shapes, metric, columns=None, device: Device | None = None, with_bounds: bool = False):
    """Squared distances (r, c) between shapes (and their error bounds with ``with_bounds``)."""
    cols = None if columns is None else [as_shape(s) for s in columns]
    return compute_matrix(
        [as_shape(s) for s in shapes], cols, metric, device or default_device(), with_bounds=with_bounds
    )


def register(
    source,
    target,
    metric,
    deformation: dict,
    noise_std: float = 1.0,
    max_iterations: int = 100,
    tolerance: float = 1e-4,
    device: Device | None = None,
    progress=None,
):
    """``registration.Registration`` of source onto target (LDDMM on control points, the
    metric's d^2 as the data term): J, data_term, regularity, control_points, momenta,
    deformed_vertices (n, input_dim), history. ``progress(record)`` after every iteration."""
    from ..compute.registration import register as _register

    return _register(
        as_shape(source),
        as_shape(target),
        metric,
        deformation,
        noise_std,
        max_iterations,
        tolerance,
        device or default_device(),
        progress,
    )
