"""Metric specifications: parsing, normalisation, and what each metric asks of the kernels.

A ``MetricSpec`` is the normalised, hashable form of the metric object (validated by the
models of ``metric_schema``): every default filled in, only the options that apply kept. ``plan`` turns a spec
and a shape into its terms: elements, pair kernel and the constant in front of each sum.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from typing import Any, Literal, get_args

import numpy as np
from pydantic import BaseModel

from . import geometry, metric_schema
from .errors import IncompatibleShapes, MetricError
from .shapes import Shape

# what a distance may be asked the gradient of: the one list (the API, the CLI, the engine)
Gradient = Literal["none", "source", "both"]
GRADIENTS: tuple[str, ...] = get_args(Gradient)
# a float or an array of them: the expressions below serve both, so that a matrix entry and
# a single distance round alike
Real = Any


@dataclasses.dataclass(frozen=True)
class MetricSpec:
    """A metric object validated (``metric_schema``) and normalised: lengthscales sorted,
    defaults filled in. ``normalization`` (curves) and ``quadrature`` (surfaces) of normal
    cycles stay None until ``for_kind`` knows which kind of shape is compared."""

    metric: str
    kernel: str
    lengthscale: tuple[float, ...]
    precision: str
    orientation: str | None = None
    normal_lengthscale: float | None = None
    normalization: str | None = None
    quadrature: str | None = None
    tolerance: float = 0.0
    method: str = "auto"

    @classmethod
    def parse(cls, obj: dict[str, Any] | MetricSpec | BaseModel | None = None, **overrides: Any) -> MetricSpec:
        """Validate a metric object and fill in its defaults.

        Raises MetricError for unknown fields, values or options that do not apply.
        """
        if isinstance(obj, MetricSpec) and not overrides:
            return obj
        if isinstance(obj, MetricSpec):
            obj = obj.to_dict()
        elif isinstance(obj, BaseModel):
            obj = obj.model_dump(exclude_none=True)
        if obj is not None and not isinstance(obj, dict):
            metric_schema.validate(obj)  # raises: not an object
        obj = dict(obj or {})
        obj.update({k: v for k, v in overrides.items() if v is not None})
        m = metric_schema.validate(obj)
        ls = m.lengthscale
        scales = tuple(sorted(ls, reverse=True)) if isinstance(ls, tuple) else (ls,)
        orientation = normal_ls = normalization = quadrature = None
        if m.metric == "varifold":
            orientation = m.orientation
            if orientation == "oriented":
                normal_ls = 0.5 if m.normal_lengthscale is None else m.normal_lengthscale
        elif m.metric == "normal_cycles":
            normalization, quadrature = m.normalization, m.quadrature
        return cls(
            m.metric,
            m.kernel,
            scales,
            m.precision,
            orientation,
            normal_ls,
            normalization,
            quadrature,
            float(m.tolerance),
            m.method,
        )

    def with_precision(self, precision: str) -> MetricSpec:
        return self if precision == self.precision else dataclasses.replace(self, precision=precision)

    @property
    def precisions(self) -> tuple[str, ...]:
        """The precisions a computation under this spec may run in, in order."""
        return ("single", "double") if self.precision == "auto" else (self.precision,)

    def for_kind(self, kind: str) -> MetricSpec:
        """This spec for shapes of ``kind`` ("surface" | "curve" | "points"): a metric of
        another kind of shape refused (point sets are measures, and measures are point
        sets), the normal-cycle option of the other kind refused, the default of this kind's
        filled in."""
        if kind == "points" and self.metric != "measure":
            raise MetricError(
                "metric",
                f"point sets have no faces or edges for {self.metric}: compare them as measures (metric 'measure')",
            )
        if kind != "points" and self.metric == "measure":
            raise MetricError(
                "metric",
                f"metric 'measure' compares point sets; these shapes are {kind}s: use currents, varifold or "
                "normal_cycles",
            )
        if self.metric != "normal_cycles":
            return self
        if kind == "curve":
            if self.quadrature is not None:
                raise MetricError(
                    "quadrature",
                    "quadrature applies to normal cycles of surfaces; these shapes are "
                    "curves (their normal cycles are exact at the vertices)",
                )
            return dataclasses.replace(self, normalization=self.normalization or "seed")
        if self.normalization is not None:
            raise MetricError(
                "normalization",
                "normalization applies to normal cycles of curves; surfaces have only the exact normalisation",
            )
        return dataclasses.replace(self, quadrature=self.quadrature or "midpoint")

    def to_dict(self) -> dict[str, Any]:
        """The normalised JSON form (a single lengthscale as a number)."""
        out = {
            "metric": self.metric,
            "kernel": self.kernel,
            "lengthscale": self.lengthscale[0] if len(self.lengthscale) == 1 else list(self.lengthscale),
        }
        for field in ("orientation", "normal_lengthscale", "normalization", "quadrature"):
            value = getattr(self, field)
            if value is not None:
                out[field] = value
        out["precision"] = self.precision
        if self.tolerance > 0:  # exact sums keep the keys they always had
            out["tolerance"] = self.tolerance
        if self.method != "auto":  # so do metrics that leave the method to the service
            out["method"] = self.method
        return out

    def with_method(self, method: str) -> MetricSpec:
        return self if method == self.method else dataclasses.replace(self, method=method)

    @property
    def spectral_refusal(self) -> str | None:
        """Why this metric has no spectral form (None: it has one)."""
        return metric_schema.spectral_refusal(self)

    def key(self) -> str:
        """A canonical string, for cache keys."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_key(cls, key: str) -> MetricSpec:
        """The spec a ``key()`` was made from (e.g. as stored with a job)."""
        return cls.parse(json.loads(key))


@dataclasses.dataclass(frozen=True)
class KernelSpec:
    """What one pair sum computes, independent of any device (the device chooses how:
    vector width, exp).

    pdim, adim : point and attribute sizes of an element
    point_kernel : "gaussian" | "cauchy"
    lengthscales : the kernel's lengthscales (a sum of kernels when several)
    pairing : "dot" | "varifold_unoriented" | "varifold_oriented" | "dotdot"
    param : pairing parameter (2 / s_n^2 for the oriented varifold)
    double : float64 pair terms instead of float32
    """

    pdim: int
    adim: int
    point_kernel: str
    lengthscales: tuple[float, ...]
    pairing: str
    param: float = 0.0
    double: bool = False


@dataclasses.dataclass(frozen=True)
class Term:
    """One pair sum of a metric: scale * sum_ij k(p_i, q_j) pair(a_i, b_j) over ``elements``."""

    elements: geometry.Elements
    kernel: KernelSpec
    scale: float


@dataclasses.dataclass
class SelfTerm:
    """<S, S> under one metric and, when computed, its gradient: ``element_gradients``, one
    (m_k, p + a) array per term of the metric's plan, with respect to the term's elements (what
    a distance's gradient combines with its cross term's before one chain rule, and what a
    cache keeps), and ``gradient``, the vertex gradient d<S,S>/dx (n, dim), where asked for
    (``engine.self_term``; ``Plan.vertex_gradient`` of the former).

    All depend on the shape and the metric only, so callers may cache them.
    """

    energy: float
    gradient: np.ndarray | None = None
    bound: float = 0.0  # on |energy - exact| from float rounding
    gradient_bound: float = 0.0  # on every row's |gradient - exact| from pairs a tolerance left out
    element_gradients: tuple[np.ndarray, ...] | None = None

    def covers(self, need_gradient: bool) -> bool:
        return not need_gradient or self.element_gradients is not None


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a metric is computed on one shape: the sum of its terms (one for every metric
    but the normal cycles of surfaces, which add a boundary term to the edge term)."""

    terms: tuple[Term, ...]

    def total(self, values: Sequence[Real]) -> Real:
        """sum_k scale_k * values[k] over the terms, added in one fixed order (floats or
        arrays alike): every path combines a metric's terms with this one expression."""
        total = self.terms[0].scale * values[0]
        for term, v in zip(self.terms[1:], values[1:]):
            total = total + term.scale * v
        return total

    def vertex_gradient(self, element_gradients: Sequence[np.ndarray]) -> np.ndarray:
        """(n, dim): a gradient on each term's elements (m_k, p + a), taken to the vertices
        and combined (``total``)."""
        return np.asarray(self.total([t.elements.vertex_gradient(g) for t, g in zip(self.terms, element_gradients)]))


def squared_from(ss: Real, tt: Real, st: Real) -> Real:
    """d^2 = (<S,S> + <T,T>) - 2 <S,T>: one expression, for floats and arrays, so that a
    matrix entry and a single distance round alike."""
    return (ss + tt) - 2.0 * st


EPS64 = 2.0**-53
AUTO_TOLERANCE = 1e-5  # precision auto redoes in double what single cannot bound by this x (<S,S> + <T,T>)


def squared_bound(ss: Real, tt: Real, st: Real, b_ss: Real, b_tt: Real, b_st: Real) -> Real:
    """A bound on |d^2 - d^2_exact| from the three sums' bounds and the rounding of
    ``squared_from`` itself (floats or arrays)."""
    return (b_ss + b_tt + 2.0 * b_st) + 4.0 * EPS64 * (abs(ss) + abs(tt) + 2.0 * abs(st))


def needs_double(ss: Real, tt: Real, bound: Real, tolerance: float = 0.0, d2: float | None = None) -> Real:
    """Whether a single-precision d^2 with this bound misses the accuracy precision auto
    promises (floats or arrays), beyond the ``tolerance`` a truncated sum was given. An
    optimiser's data term (``d2`` given: a registration's, an atlas's) must also round
    within AUTO_TOLERANCE of d^2 itself: the optimiser compares its changes, which shrink
    with d^2 as the shapes come to match, not with <S,S> + <T,T>; beyond that its line
    searches stall on the rounding (what a tolerance skips stays in its own units: double
    precision would not sum it)."""
    selves = abs(ss) + abs(tt)
    scale = (AUTO_TOLERANCE + tolerance) * selves
    if d2 is not None:
        scale = min(scale, AUTO_TOLERANCE * abs(d2) + tolerance * selves)
    return bound > scale


def applicable(spec: MetricSpec, kind: str, dim: int) -> MetricSpec:
    """``spec`` for shapes of ``kind`` compared in ``dim`` dimensions, or MetricError where
    it does not apply (an option of the other kind; normal cycles of surfaces in 2D)."""
    spec = spec.for_kind(kind)
    if spec.metric == "normal_cycles" and kind == "surface" and dim != 3:
        raise MetricError(
            "metric",
            "normal cycles of planar (2D) surfaces are not defined: use their boundary curve, or currents/varifold",
        )
    return spec


def plan(spec: MetricSpec, shape: Shape) -> Plan:
    """The terms (elements, pair kernel, constant) of ``spec`` on ``shape`` (checked to apply
    to it: ``BoundMetric.plan`` is the same without the check)."""
    return _plan(applicable(spec, shape.kind, shape.dim), shape)


def _plan(spec: MetricSpec, shape: Shape) -> Plan:
    if spec.precision == "auto":
        raise ValueError("plan a concrete precision: auto runs single, then double where needed")
    double = spec.precision == "double"

    def term(elements: geometry.Elements, pairing: str = "dot", scale: float = 1.0, param: float = 0.0) -> Term:
        return Term(
            elements,
            KernelSpec(elements.pdim, elements.adim, spec.kernel, spec.lengthscale, pairing, param, double),
            scale,
        )

    if spec.metric == "currents":
        return Plan((term(geometry.currents(shape)),))
    if spec.metric == "measure":  # w w': a dot product of one-number attributes
        return Plan((term(geometry.representation(shape, "measure")),))
    if spec.metric == "varifold":
        orientation = spec.orientation or "oriented"
        param = 2.0 / (spec.normal_lengthscale or 0.5) ** 2 if orientation == "oriented" else 0.0
        return Plan((term(geometry.varifold(shape), "varifold_" + orientation, param=param),))
    if shape.kind == "curve":
        if spec.normalization == "seed":
            scale = math.pi**2 / 4.0
        else:
            scale = 4.0 if shape.dim == 2 else math.pi**2
        return Plan((term(geometry.normal_cycle(shape), scale=scale),))
    # surfaces: 4 sum [int_e int_e' k] <t_e,t_e'><N_e,N_e'> + pi^2 sum k <A_v,A_v'> (metrics.md)
    edges = geometry.representation(shape, "nc_edges" if spec.quadrature == "midpoint" else "nc_edges_gauss2")
    return Plan(
        (term(edges, "dotdot", scale=4.0), term(geometry.representation(shape, "nc_boundary"), scale=math.pi**2))
    )


KIND_NAMES = {"surface": "surface", "curve": "curve", "points": "point set"}  # a kind in a sentence


def check_compatible(source: Shape, target: Shape) -> int:
    """The dimension two shapes are compared in (metrics.md): the same kind is required;
    two planar shapes are compared in 2D, a planar and a 3D shape in 3D (the planar one at
    z = 0)."""
    if source.kind != target.kind:
        raise IncompatibleShapes(f"cannot compare a {KIND_NAMES[source.kind]} with a {KIND_NAMES[target.kind]}")
    return max(source.dim, target.dim)


def depends_on_dimension(spec: MetricSpec, kind: str) -> bool:
    """Whether a planar pair compared in 2D gets another value than in 3D: the exact
    normalisation of curves' normal cycles (4 in 2D, pi^2 in 3D), and the normal cycles of
    surfaces (defined in 3D only). Currents, varifolds and the seed normalisation give the
    same numbers in either dimension."""
    if spec.metric != "normal_cycles":
        return False
    return kind == "surface" or spec.normalization == "exact"


def check_matrix_compatible(kinds: list[tuple[str, int]], spec: MetricSpec) -> tuple[int, MetricSpec]:
    """The dimension a matrix over shapes of these (kind, dim) is computed in (every pair in
    one dimension), and ``spec`` as it applies to them.

    Raises IncompatibleShapes for two kinds, or for planar and 3D shapes together under a
    metric whose value depends on the comparison's dimension; MetricError where the metric
    does not apply.
    """
    kind = kinds[0][0]
    for other, _ in kinds:
        if other != kind:
            raise IncompatibleShapes(
                f"cannot compare a {KIND_NAMES[kind]} with a {KIND_NAMES[other]}: a matrix compares shapes of one kind"
            )
    dims = {d for _, d in kinds}
    if len(dims) > 1 and depends_on_dimension(spec, kind):
        what = (
            "normal cycles of surfaces are defined in 3D only"
            if kind == "surface"
            else "the exact normalisation of normal cycles is 4 in 2D and pi^2 in 3D"
        )
        raise IncompatibleShapes(
            f"this matrix mixes planar and 3D {kind}s, and {what}: a pair of planar shapes "
            "would not be compared as in /distances; compute the planar shapes in a matrix of their own"
        )
    dim = max(dims)
    return dim, applicable(spec, kind, dim)


def self_term_key(spec: MetricSpec, shape_dim: int, dim: int) -> str:
    """The cache key of <S,S> for a ``shape_dim`` shape compared in ``dim`` dimensions
    (a planar shape's self-term in 3D is another sum, rounded apart); the exact sums' key
    whatever the method asked for (self-terms are summed exactly)."""
    key = spec.with_method("auto").key()
    return key if shape_dim == dim else f"{key}|{dim}d"


@dataclasses.dataclass(frozen=True)
class BoundMetric:
    """A metric applied to shapes of one ``kind`` compared in ``dim`` dimensions: made once,
    where a request is validated (``bind``, ``bind_matrix``), and passed down unchanged to
    the store, the engine and the job runner, none of which checks it again. ``spec`` is the
    kind's (``for_kind``) and applies to such shapes (``applicable``)."""

    spec: MetricSpec
    kind: str
    dim: int

    @property
    def precisions(self) -> tuple[str, ...]:
        return self.spec.precisions

    def with_precision(self, precision: str) -> BoundMetric:
        return (
            self
            if precision == self.spec.precision
            else dataclasses.replace(self, spec=self.spec.with_precision(precision))
        )

    def plan(self, shape: Shape) -> Plan:
        """The terms of the metric on ``shape``, a shape of this kind already in ``dim``
        dimensions (``Shape.embedded``), in the spec's concrete precision."""
        return _plan(self.spec, shape)

    def self_term_key(self, shape_dim: int) -> str:
        """The cache key of <S,S> of one of the shapes (of ``shape_dim`` dimensions)."""
        return self_term_key(self.spec, shape_dim, self.dim)

    def to_dict(self) -> dict[str, Any]:
        """What a job keeps of the binding beside its metric's key."""
        return {"kind": self.kind, "dim": self.dim}

    @classmethod
    def stored(cls, key: str, kind: str, dim: int) -> BoundMetric:
        """A binding as a job record kept it (``MetricSpec.key``, ``to_dict``)."""
        return cls(applicable(MetricSpec.from_key(key), kind, dim), kind, dim)


def bind(
    metric: dict[str, Any] | MetricSpec | BoundMetric | BaseModel | None, source: Shape, target: Shape
) -> BoundMetric:
    """``metric`` applied to the pair (source, target): IncompatibleShapes for two kinds,
    MetricError where the metric does not apply. A binding is returned as it is."""
    if isinstance(metric, BoundMetric):
        return metric
    dim = check_compatible(source, target)
    return BoundMetric(applicable(MetricSpec.parse(metric), source.kind, dim), source.kind, dim)


def bind_in(metric: dict[str, Any] | MetricSpec | BaseModel, source: Shape, target: Shape, dim: int) -> BoundMetric:
    """``metric`` applied to the pair compared in ``dim`` dimensions, at least theirs (the
    objects of a registration moved together in the dimension of the largest)."""
    check_compatible(source, target)
    return BoundMetric(applicable(MetricSpec.parse(metric), source.kind, dim), source.kind, dim)


def bind_objects(
    metrics: Sequence[dict[str, Any] | MetricSpec | BoundMetric | BaseModel],
    sources: Sequence[Shape],
    targets: Sequence[Shape],
) -> list[BoundMetric]:
    """Each object k's metric bound to (sources[k], targets[k]), all in the dimension of the
    largest pair (a registration moves them together): bindings already in it as they are."""
    bound = [bind(m, s, t) for m, s, t in zip(metrics, sources, targets)]
    dim = max(b.dim for b in bound)
    return [b if b.dim == dim else bind_in(b.spec, s, t, dim) for b, s, t in zip(bound, sources, targets)]


def bind_matrix(metric: dict[str, Any] | MetricSpec | BaseModel, kinds: list[tuple[str, int]]) -> BoundMetric:
    """``metric`` applied to a matrix over shapes of these (kind, dim) (``check_matrix_compatible``)."""
    dim, spec = check_matrix_compatible(kinds, MetricSpec.parse(metric))
    return BoundMetric(spec, kinds[0][0], dim)


def bind_one(metric: dict[str, Any] | MetricSpec | BaseModel, shape: Shape) -> BoundMetric:
    """``metric`` applied to one shape in its own dimension (its self-term)."""
    return BoundMetric(applicable(MetricSpec.parse(metric), shape.kind, shape.dim), shape.kind, shape.dim)
