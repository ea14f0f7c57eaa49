"""The metric object as a typed schema: one pydantic model per metric, a union on ``metric``.

The same models validate the HTTP bodies, the CLI's options and the Python API's dicts, and
give ``openapi.json`` every field with its type, default and bounds. Their errors are
translated into ``MetricError`` with the field named and a sentence a person can act on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, TypeAdapter, ValidationError, model_validator
from pydantic.functional_validators import PlainValidator
from pydantic.json_schema import WithJsonSchema
from pydantic_core import PydanticCustomError

from .errors import MetricError

# each set of choices once: the Literal (the schema's enum) and its tuple (the CLI's choices)
MetricName = Literal["currents", "normal_cycles", "varifold", "measure"]
KernelName = Literal["gaussian", "cauchy"]
Orientation = Literal["oriented", "unoriented"]
Normalization = Literal["seed", "exact"]
Quadrature = Literal["midpoint", "gauss2"]
Precision = Literal["auto", "single", "double"]
Method = Literal["auto", "exact", "spectral"]
METRICS: tuple[str, ...] = get_args(MetricName)
KERNELS: tuple[str, ...] = get_args(KernelName)
ORIENTATIONS: tuple[str, ...] = get_args(Orientation)
NORMALIZATIONS: tuple[str, ...] = get_args(Normalization)
QUADRATURES: tuple[str, ...] = get_args(Quadrature)
PRECISIONS: tuple[str, ...] = get_args(Precision)
METHODS: tuple[str, ...] = get_args(Method)
MAX_SCALES = 16  # lengthscales of one multiscale kernel: each is a full pass over the pairs
# lengthscales float64 can square and divide by, with room for the coordinates around them
LENGTHSCALE_RANGE = (1e-150, 1e150)
MAX_SCALE_RATIO = 1e15  # largest / smallest lengthscale of a multiscale kernel (float32 coefficients)
NORMAL_LENGTHSCALE_RANGE = (1e-4, 1e4)  # 2 / s_n^2 stays a float32
MAX_TOLERANCE = 0.1  # the largest tolerance of a truncated sum, relative to <S,S> + <T,T>

# options that belong to one metric (or one kind of shape), and where they apply
APPLIES_TO = {
    "orientation": "metric 'varifold'",
    "normal_lengthscale": "the oriented varifold",
    "normalization": "metric 'normal_cycles'",
    "quadrature": "metric 'normal_cycles'",
}
# why a metric has no spectral form (method "spectral" refused; "auto" sums it exactly)
NOT_SPECTRAL = {
    "varifold_oriented": "the oriented varifold's exp(<u, u'>) is not a finite sum of products of the two normals",
    "cauchy": "the Cauchy kernel's Fourier transform decays as exp(-l |w|) and its tail as 1 / r^2: "
    "no grid of a reasonable size bounds its periodisation",
    "tolerance": "a tolerance truncates exact sums; the spectral path has its own grid tolerance",
}
HINTS = {
    "sigma": "; kernels here take a lengthscale l in exp(-r^2 / (2 l^2)): for exp(-r^2 / sigma^2) "
    "(Deformetrica, KeOps) use lengthscale = sigma / sqrt(2)",
    "width": "; for Deformetrica's kernel width use lengthscale = width / sqrt(2)",
}


def _refuse(field: str, message: str) -> PydanticCustomError:
    return PydanticCustomError("metric_value", "{message}", {"field": field, "message": message})


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:20]}...{text[-8:]} ({len(text)} characters)"


def _number(value: Any, field: str, wrong: str) -> float:
    """``value`` as a float (a huge integer as inf), or the refusal ``wrong`` for anything
    that is no number (booleans included)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _refuse(field, f"{wrong}; got {_shown(value)}")
    try:
        return float(value)
    except OverflowError:
        return math.inf


def _positive(value: Any, field: str, bounds: tuple[float, float] | None = None) -> float:
    wrong = f"{field} must be a positive number"
    v = _number(value, field, wrong)
    if math.isnan(v) or v <= 0:
        raise _refuse(field, f"{wrong}; got {_shown(value)}")
    if bounds is not None and not bounds[0] <= v <= bounds[1]:
        raise _refuse(field, f"{field} must be between {bounds[0]:g} and {bounds[1]:g}; got {_shown(value)}")
    return v


def _lengthscales(value: Any) -> float | tuple[float, ...]:
    if isinstance(value, (list, tuple)):
        if not value:
            raise _refuse("lengthscale", "lengthscale list is empty")
        if len(value) > MAX_SCALES:
            raise _refuse("lengthscale", f"lengthscale lists hold at most {MAX_SCALES} scales; got {len(value)}")
        scales = tuple(_positive(v, "lengthscale", LENGTHSCALE_RANGE) for v in value)
        if max(scales) > MAX_SCALE_RATIO * min(scales):
            raise _refuse(
                "lengthscale",
                f"the largest lengthscale of a list may be at most {MAX_SCALE_RATIO:g} "
                f"times the smallest; got {max(scales):g} and {min(scales):g}",
            )
        return scales
    return _positive(value, "lengthscale", LENGTHSCALE_RANGE)


_POSITIVE = {"type": "number", "minimum": LENGTHSCALE_RANGE[0], "maximum": LENGTHSCALE_RANGE[1]}
Lengthscale = Annotated[
    Any,
    PlainValidator(_lengthscales),
    WithJsonSchema(
        {
            "oneOf": [_POSITIVE, {"type": "array", "items": _POSITIVE, "minItems": 1, "maxItems": MAX_SCALES}],
            "description": "l of the point kernel, > 0; a list means the sum of the kernels (multiscale)",
            "examples": [1.0, [2.0, 0.5]],
        }
    ),
]


def _tolerance(value: Any) -> float:
    wrong = f"tolerance must be a number from 0 to {MAX_TOLERANCE:g}"
    v = _number(value, "tolerance", wrong)
    if not 0.0 <= v <= MAX_TOLERANCE:
        raise _refuse("tolerance", f"{wrong}; got {_shown(value)}")
    return v


Tolerance = Annotated[
    Any,
    PlainValidator(_tolerance),
    WithJsonSchema(
        {
            "type": "number",
            "minimum": 0,
            "maximum": MAX_TOLERANCE,
            "default": 0,
            "description": "0: every pair summed; t > 0 (gaussian kernels): pairs may be skipped while "
            "|d^2 - d^2_exact| <= t (<S,S> + <T,T>) beyond float rounding, stated in error_bound",
        }
    ),
]
NormalLengthscale = Annotated[
    Any,
    PlainValidator(lambda v: _positive(v, "normal_lengthscale", NORMAL_LENGTHSCALE_RANGE)),
    WithJsonSchema(
        {
            "type": "number",
            "minimum": NORMAL_LENGTHSCALE_RANGE[0],
            "maximum": NORMAL_LENGTHSCALE_RANGE[1],
            "default": 0.5,
            "description": "s_n of the oriented varifold",
        }
    ),
]


class _Metric(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    kernel: KernelName = Field("gaussian", description="gaussian exp(-r^2 / (2 l^2)) or cauchy 1 / (1 + r^2 / l^2)")
    lengthscale: Lengthscale = Field(...)
    precision: Precision = Field(
        "auto",
        description="single: float32 pair terms with float64 sums; double: float64 throughout; auto: single, "
        "redone in double where the single-precision error bound exceeds 1e-5 (<S,S> + <T,T>) "
        "(a registration's or an atlas's data term: or 1e-5 d^2)",
    )
    tolerance: Tolerance = Field(0.0)
    method: Method = Field(
        "auto",
        description="exact: the pair sums; spectral (gaussian kernels, pairings that are sums of products; "
        "matrices, queries and distances with their gradients): Fourier coefficients, error_bound rigorous and "
        "error_estimate the NUFFT's; auto: for matrices and queries spectral where the cost model says it is "
        "faster and its bound holds, else exact; distances exact (docs/metrics.md)",
    )

    @model_validator(mode="after")
    def _tolerance_needs_a_gaussian(self) -> _Metric:
        if self.kernel == "cauchy" and self.tolerance > 0:
            raise _refuse(
                "tolerance",
                "a tolerance needs the gaussian kernel: the cauchy kernel's tails fall as "
                "1 / r^2, so no pair is negligible with a bound",
            )
        if self.method == "spectral":
            why = spectral_refusal(self)
            if why is not None:
                raise _refuse("method", f"method spectral does not apply: {why}")
        return self


class CurrentsMetric(_Metric):
    """Currents: face centres and area-weighted normals (edge midpoints and vectors)."""

    metric: Literal["currents"] = "currents"
    model_config = ConfigDict(
        extra="forbid", frozen=True, json_schema_extra={"examples": [{"metric": "currents", "lengthscale": 1.0}]}
    )


class NormalCyclesMetric(_Metric):
    """Normal cycles: curvature-sensitive (vertices of curves; edges and boundary of surfaces)."""

    metric: Literal["normal_cycles"]
    normalization: Normalization | None = Field(
        None, description="curves only (default seed: pi^2/4; exact: 4 in 2D, pi^2 in 3D)"
    )
    quadrature: Quadrature | None = Field(
        None, description="surfaces only (default midpoint; gauss2: 2 x 2 Gauss nodes per edge pair)"
    )


class VarifoldMetric(_Metric):
    """Varifolds: unit normals weighted by area, paired by g(<u, v>)."""

    metric: Literal["varifold"]
    orientation: Orientation = Field(
        "oriented", description="oriented: g(s) = exp(2 (s - 1) / s_n^2); unoriented: g(s) = s^2"
    )
    normal_lengthscale: NormalLengthscale | None = Field(None)

    @model_validator(mode="after")
    def _normal_lengthscale_is_oriented(self) -> VarifoldMetric:
        if self.orientation == "unoriented" and self.normal_lengthscale is not None:
            raise _refuse("normal_lengthscale", "normal_lengthscale applies to the oriented varifold only")
        return self


class MeasureMetric(_Metric):
    """Point sets as measures: each point a mass of its weight, paired by w w' (the kernel
    MMD, GeomLoss's "gaussian")."""

    metric: Literal["measure"]


def _tag(value: Any) -> Any:
    if isinstance(value, dict):
        return value.get("metric", "currents")
    return getattr(value, "metric", None)


Metric = Annotated[
    Annotated[CurrentsMetric, Tag("currents")]
    | Annotated[NormalCyclesMetric, Tag("normal_cycles")]
    | Annotated[VarifoldMetric, Tag("varifold")]
    | Annotated[MeasureMetric, Tag("measure")],
    Discriminator(_tag),
]
_ADAPTER = TypeAdapter(Metric)
_CHOICES = {
    "metric": METRICS,
    "kernel": KERNELS,
    "precision": PRECISIONS,
    "orientation": ORIENTATIONS,
    "normalization": NORMALIZATIONS,
    "quadrature": QUADRATURES,
    "method": METHODS,
}
_ALL_FIELDS = set(_CHOICES) | {"lengthscale", "normal_lengthscale", "tolerance"}


def spectral_refusal(metric: Any) -> str | None:
    """Why a metric (its fields: kernel, metric, orientation, tolerance) has no spectral form;
    None where it has one."""
    if metric.kernel != "gaussian":
        return NOT_SPECTRAL["cauchy"]
    if metric.metric == "varifold" and (getattr(metric, "orientation", None) or "oriented") == "oriented":
        return NOT_SPECTRAL["varifold_oriented"]
    if metric.tolerance > 0:
        return NOT_SPECTRAL["tolerance"]
    return None


def metric_error(errors: Sequence[Mapping[str, Any]], obj: Any = None) -> MetricError:
    """The one MetricError for pydantic's errors of a metric object (locations relative to
    it): unknown fields first, then options that apply elsewhere, then the first bad value."""
    if not isinstance(obj, (dict, BaseModel)) and obj is not None:
        return MetricError("metric", f"the metric must be an object with a lengthscale; got {obj!r}")
    extras = sorted({str(e["loc"][-1]) for e in errors if e["type"] == "extra_forbidden"})
    unknown = [f for f in extras if f not in _ALL_FIELDS]
    if unknown:
        hint = "".join(HINTS.get(f, "") for f in unknown)
        return MetricError(unknown[0], f"unknown metric field(s): {', '.join(unknown)}{hint}")
    if extras:
        return MetricError(extras[0], f"{extras[0]} applies to {APPLIES_TO[extras[0]]} only")
    for e in errors:
        loc = [str(p) for p in e["loc"]]
        field = loc[1] if len(loc) > 1 else "metric"
        if e["type"] in ("union_tag_invalid", "union_tag_not_found"):
            got = obj.get("metric") if isinstance(obj, dict) else None
            return MetricError("metric", f"metric must be one of {', '.join(METRICS)}; got {got!r}")
        if e["type"] == "metric_value":
            return MetricError(e["ctx"]["field"], e["ctx"]["message"])
        if e["type"] == "missing" and field == "lengthscale":
            return MetricError("lengthscale", "lengthscale is required (a number or a list of numbers, > 0)")
        if e["type"] == "literal_error" and field in _CHOICES:
            return MetricError(field, f"{field} must be one of {', '.join(_CHOICES[field])}; got {e['input']!r}")
        if e["type"] in ("model_type", "model_attributes_type", "dict_type"):
            return MetricError("metric", f"the metric must be an object with a lengthscale; got {e['input']!r}")
    first = errors[0]
    return MetricError(str(first["loc"][-1]) if first["loc"] else "metric", str(first["msg"]))


def validate(obj: Any) -> CurrentsMetric | NormalCyclesMetric | VarifoldMetric | MeasureMetric:
    """The metric object as its model; raises MetricError."""
    if isinstance(obj, (CurrentsMetric, NormalCyclesMetric, VarifoldMetric, MeasureMetric)):
        return obj
    if not isinstance(obj, dict):
        raise metric_error([], obj)
    try:
        return _ADAPTER.validate_python(obj)
    except ValidationError as exc:
        raise metric_error(exc.errors(include_url=False), obj) from None
