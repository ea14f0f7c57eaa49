"""A PyTorch bridge (the optional extra ``torch``): d^2 between a shape whose vertices are a
tensor and a fixed target, as a ``torch.autograd.Function`` whose backward is the service's
exact gradient, so that it drops into PyTorch registration code as the data term.

    import torch
    from service.interfaces.torch import shape_distance

    x = torch.tensor(vertices, requires_grad=True)
    loss = shape_distance(x, faces, "target.vtk", {"lengthscale": 5.0})
    loss.backward()                    # x.grad: d d^2 / d x, (n, d), in x's dtype

``target`` is a path, ``(vertices, faces | edges)`` arrays, a ``Shape``, or the id of a shape
stored by a service (with ``client=service.interfaces.client.Client(...)``). CPU tensors, float32 or
float64; the distance itself is computed by the OpenCL kernels (in double for float64 input).
"""

from __future__ import annotations

import numpy as np
import torch

from ..compute import engine
from ..compute.device import Device, default_device
from ..domain.shapes import Shape, from_arrays
from .python import as_shape


def _target(target, client) -> Shape:
    if (
        client is not None
        and isinstance(target, str)
        and not target.endswith(tuple(".ply .obj .stl .off .glb .vtk .json".split()))
    ):
        vertices, cells = client.geometry(target)
        return as_shape((vertices, cells))
    return as_shape(target)


class _ShapeDistance(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, cells, target: Shape, metric: dict, device: Device):
        v = x.detach().cpu().numpy().astype(np.float64)
        c = np.asarray(cells)
        source = from_arrays(v, edges=c) if c.shape[1] == 2 else from_arrays(v, faces=c)
        r = engine.squared_distance(source, target, metric, gradient="source", device=device)
        ctx.save_for_backward(torch.from_numpy(np.ascontiguousarray(r.source_gradient)).to(x.dtype))
        return x.new_tensor(r.squared_distance)

    @staticmethod
    def backward(ctx, grad_output):
        (g,) = ctx.saved_tensors
        return grad_output * g, None, None, None, None


def shape_distance(x: torch.Tensor, cells, target, metric: dict, client=None, device: Device | None = None):
    """d^2(S(x), target) with S the shape of vertices ``x`` (n, d) and ``cells`` (faces (m, 3)
    or edges (m, 2)); differentiable in ``x``. Float64 input computes in double precision
    unless the metric says otherwise."""
    if x.dtype not in (torch.float32, torch.float64) or x.device.type != "cpu":
        raise TypeError("shape_distance takes a float32 or float64 tensor on the CPU")
    metric = dict(metric)
    if x.dtype == torch.float64:
        metric.setdefault("precision", "double")
    cells = cells.detach().cpu().numpy() if isinstance(cells, torch.Tensor) else np.asarray(cells)
    return _ShapeDistance.apply(x, cells, _target(target, client), metric, device or default_device())
