"""Metric specifications: parsing, normalisation, and what each metric asks of the kernels.

A ``MetricSpec`` is the normalised, hashable form of the JSON metric object of api.md: every
default filled in, only the options that apply to the metric kept. ``plan`` turns a spec
and a shape into its terms: elements, pair kernel and the constant in front of each sum.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from . import geometry
from .opencl import PairKernel
from .shapes import Shape

METRICS = ("currents", "normal_cycles", "varifold")
KERNELS = ("gaussian", "cauchy")
ORIENTATIONS = ("oriented", "unoriented")
NORMALIZATIONS = ("seed", "exact")
QUADRATURES = ("midpoint", "gauss2")
PRECISIONS = ("single", "double")
_FIELDS = ("metric", "kernel", "lengthscale", "orientation", "normal_lengthscale",
           "normalization", "quadrature", "precision")


class MetricError(ValueError):
    """A metric specification that cannot be used; ``field`` names the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


def _choice(obj: dict, field: str, choices: tuple[str, ...], default: str) -> str:
    value = obj.get(field, default)
    if value not in choices:
        raise MetricError(field, f"{field} must be one of {', '.join(choices)}; got {value!r}")
    return value


def _positive(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MetricError(field, f"{field} must be a positive number; got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise MetricError(field, f"{field} must be a positive number; got {value!r}")
    return v


@dataclasses.dataclass(frozen=True)
class MetricSpec:
    metric: str
    kernel: str
    lengthscale: tuple[float, ...]
    precision: str
    orientation: str | None = None
    normal_lengthscale: float | None = None
    normalization: str | None = None
    quadrature: str | None = None

    @classmethod
    def parse(cls, obj: "dict | MetricSpec | None" = None, **overrides) -> "MetricSpec":
        """Validate a metric object (api.md) and fill in its defaults.

        Raises MetricError for unknown fields, values or options that do not apply.
        """
        if isinstance(obj, MetricSpec):
            obj = obj.to_dict()
        obj = dict(obj or {})
        obj.update({k: v for k, v in overrides.items() if v is not None})
        unknown = set(obj) - set(_FIELDS)
        if unknown:
            raise MetricError(sorted(unknown)[0], f"unknown metric field(s): {', '.join(sorted(unknown))}")
        metric = _choice(obj, "metric", METRICS, "currents")
        kernel = _choice(obj, "kernel", KERNELS, "gaussian")
        precision = _choice(obj, "precision", PRECISIONS, "single")
        if "lengthscale" not in obj:
            raise MetricError("lengthscale", "lengthscale is required (a number or a list of numbers, > 0)")
        ls = obj["lengthscale"]
        if isinstance(ls, (list, tuple)):
            if not ls:
                raise MetricError("lengthscale", "lengthscale list is empty")
            scales = tuple(sorted((_positive(v, "lengthscale") for v in ls), reverse=True))
        else:
            scales = (_positive(ls, "lengthscale"),)

        def only_for(field: str, allowed: bool, where: str):
            if field in obj and not allowed:
                raise MetricError(field, f"{field} applies to {where} only")

        only_for("orientation", metric == "varifold", "metric 'varifold'")
        only_for("normalization", metric == "normal_cycles", "metric 'normal_cycles'")
        only_for("quadrature", metric == "normal_cycles", "metric 'normal_cycles'")
        orientation = normal_ls = normalization = quadrature = None
        if metric == "varifold":
            orientation = _choice(obj, "orientation", ORIENTATIONS, "oriented")
            only_for("normal_lengthscale", orientation == "oriented", "the oriented varifold")
            if orientation == "oriented":
                normal_ls = _positive(obj.get("normal_lengthscale", 0.5), "normal_lengthscale")
        else:
            only_for("normal_lengthscale", False, "the oriented varifold")
        if metric == "normal_cycles":
            normalization = _choice(obj, "normalization", NORMALIZATIONS, "seed")
            quadrature = _choice(obj, "quadrature", QUADRATURES, "midpoint")
        return cls(metric, kernel, scales, precision, orientation, normal_ls, normalization, quadrature)

    def to_dict(self) -> dict:
        """The normalised JSON form (a single lengthscale as a number)."""
        out = {"metric": self.metric, "kernel": self.kernel,
               "lengthscale": self.lengthscale[0] if len(self.lengthscale) == 1 else list(self.lengthscale)}
        for field in ("orientation", "normal_lengthscale", "normalization", "quadrature"):
            value = getattr(self, field)
            if value is not None:
                out[field] = value
        out["precision"] = self.precision
        return out

    def key(self) -> str:
        """A canonical string, for cache keys."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_key(cls, key: str) -> "MetricSpec":
        """The spec a ``key()`` was made from (e.g. as stored with a job)."""
        return cls.parse(json.loads(key))


class IncompatibleShapes(ValueError):
    """Two shapes that a metric cannot compare (kind or dimension differ)."""


@dataclasses.dataclass(frozen=True)
class Term:
    """One pair sum of a metric: scale * sum_ij k(p_i, q_j) pair(a_i, b_j) over ``elements``."""

    elements: geometry.Elements
    kernel: PairKernel
    scale: float


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a metric is computed on one shape: the sum of its terms (one for every metric
    but the normal cycles of surfaces, which add a boundary term to the edge term)."""

    terms: tuple[Term, ...]


def plan(spec: MetricSpec, shape: Shape) -> Plan:
    """The terms (elements, pair kernel, constant) of ``spec`` on ``shape``."""
    if spec.kernel == "gaussian":
        coefs = tuple(1.0 / (2.0 * l * l) for l in spec.lengthscale)
    else:
        coefs = tuple(1.0 / (l * l) for l in spec.lengthscale)
    double = spec.precision == "double"

    def term(elements, pairing="dot", scale=1.0, param=0.0) -> Term:
        # 16 float lanes per work-item (one AVX-512 register, or two AVX2 chains that hide
        # exp's latency) measured 1.5x faster than 8; in double 8 lanes: 16 was slower on
        # PyPI's PoCL (bench/results/pair-*.json)
        kernel = PairKernel(elements.pdim, elements.adim, spec.kernel, coefs, pairing, param, double,
                            vw=8 if double else 16)
        return Term(elements, kernel, scale)

    if spec.metric == "currents":
        return Plan((term(geometry.currents(shape)),))
    if spec.metric == "varifold":
        param = 2.0 / spec.normal_lengthscale**2 if spec.orientation == "oriented" else 0.0
        return Plan((term(geometry.varifold(shape), "varifold_" + spec.orientation, param=param),))
    if shape.kind == "curve":
        if spec.normalization == "seed":
            scale = math.pi**2 / 4.0
        else:
            scale = 4.0 if shape.dim == 2 else math.pi**2
        return Plan((term(geometry.normal_cycle(shape), scale=scale),))
    if shape.dim != 3:
        raise MetricError("metric", "normal cycles of planar (2D) surfaces are not defined: "
                          "use their boundary curve, or currents/varifold")
    # surfaces: 4 sum [int_e int_e' k] <t_e,t_e'><N_e,N_e'> + pi^2 sum k <A_v,A_v'> (metrics.md)
    edges = geometry.representation(shape, "nc_edges" if spec.quadrature == "midpoint" else "nc_edges_gauss2")
    return Plan((term(edges, "dotdot", scale=4.0),
                 term(geometry.representation(shape, "nc_boundary"), scale=math.pi**2)))


def check_compatible(source: Shape, target: Shape) -> int:
    """The dimension two shapes are compared in (metrics.md): the same kind is required;
    two planar shapes are compared in 2D, a planar and a 3D shape in 3D (the planar one at
    z = 0)."""
    if source.kind != target.kind:
        raise IncompatibleShapes(f"cannot compare a {source.kind} with a {target.kind}")
    return max(source.dim, target.dim)


def depends_on_dimension(spec: MetricSpec, kind: str) -> bool:
    """Whether a planar pair compared in 2D gets another value than in 3D: the exact
    normalisation of curves' normal cycles (4 in 2D, pi^2 in 3D), and the normal cycles of
    surfaces (defined in 3D only). Currents, varifolds and the seed normalisation give the
    same numbers in either dimension."""
    if spec.metric != "normal_cycles":
        return False
    return kind == "surface" or spec.normalization == "exact"


def check_matrix_compatible(kinds: list[tuple[str, int]], spec: MetricSpec) -> int:
    """The dimension a matrix over shapes of these (kind, dim) is computed in (every pair in
    one dimension).

    Raises IncompatibleShapes for two kinds, or for planar and 3D shapes together under a
    metric whose value depends on the comparison's dimension.
    """
    kind = kinds[0][0]
    for other, _ in kinds:
        if other != kind:
            raise IncompatibleShapes(f"cannot compare a {kind} with a {other}: a matrix compares shapes of one kind")
    dims = {d for _, d in kinds}
    if len(dims) > 1 and depends_on_dimension(spec, kind):
        what = ("normal cycles of surfaces are defined in 3D only" if kind == "surface"
                else "the exact normalisation of normal cycles is 4 in 2D and pi^2 in 3D")
        raise IncompatibleShapes(
            f"this matrix mixes planar and 3D {kind}s, and {what}: a pair of planar shapes "
            "would not be compared as in /distances; compute the planar shapes in a matrix of their own")
    return max(dims)


def self_term_key(spec: MetricSpec, shape_dim: int, dim: int) -> str:
    """The cache key of <S,S> for a ``shape_dim`` shape compared in ``dim`` dimensions
    (a planar shape's self-term in 3D is another sum, rounded apart)."""
    return spec.key() if shape_dim == dim else f"{spec.key()}|{dim}d"
