"""The deformation model of a registration as asked for: its kernel's lengthscale, its control
points (a grid over the source, or given), the shooting's time points, validated with clear
errors (``InvalidRequest``) before anything runs."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Final, TypeGuard

import numpy as np

from .errors import InvalidRequest

MAX_CONTROL_POINTS = 20_000  # K(q, q) and its differences are dense: (n, n, d) float64
# lengthscales and spacings whose squares and inverse squares float64 holds as normal numbers
LENGTH_RANGE = (1e-150, 1e150)
# a kernel narrower than this fraction of the source moves each vertex alone: no deformation
MIN_RELATIVE_LENGTHSCALE = 1e-6


# the variables L-BFGS-B works on: z with p0 = K(q, q)^a z, a by name (docs/registration.md)
MOMENTA_VARIABLES = {"momenta": 0.0, "whitened": -0.5, "smoothed": 0.5}
# an atlas's where its deformation names none (a registration's: "momenta"): whitened met the
# tolerance sooner, at a lower J, on the largest cohort measured (docs/atlas.md)
ATLAS_MOMENTA_VARIABLES: Final = "whitened"


@dataclasses.dataclass(frozen=True)
class Deformation:
    """The deformation model: Gaussian kernel of ``lengthscale`` (l_V), control points
    on a ``"grid"`` of ``spacing`` (default sqrt(2) l_V) or given (n, d), ``time_points``
    of the shooting, control points optimised unless ``freeze_control_points``; the
    optimiser works on ``momenta_variables`` (a name of ``MOMENTA_VARIABLES``)."""

    lengthscale: float
    control_points: str | tuple[tuple[float, ...], ...] = "grid"
    spacing: float | None = None
    time_points: int = 20
    freeze_control_points: bool = False
    momenta_variables: str = "momenta"

    @property
    def momenta_power(self) -> float:
        """a of p0 = K^a z."""
        return MOMENTA_VARIABLES[self.momenta_variables]

    @staticmethod
    def parse(obj: dict[str, Any] | None) -> Deformation:
        obj = dict(obj or {})
        unknown = set(obj) - {f.name for f in dataclasses.fields(Deformation)}
        if unknown:
            raise InvalidRequest(f"unknown deformation fields: {', '.join(sorted(unknown))}", code="bad-deformation")
        l = obj.get("lengthscale")
        if not positive(l):
            raise InvalidRequest(
                f"deformation.lengthscale must be a positive number; got {l!r}", code="bad-deformation"
            )
        spacing = obj.get("spacing")
        if spacing is not None and not positive(spacing):
            raise InvalidRequest(
                f"deformation.spacing must be a positive number; got {spacing!r}", code="bad-deformation"
            )
        for field, value in (("lengthscale", l), ("spacing", spacing)):
            if value is not None:
                check_length(value, f"deformation.{field}", "bad-deformation")
        tp = obj.get("time_points", 20)
        if isinstance(tp, bool) or not isinstance(tp, int) or not 2 <= tp <= 1000:
            raise InvalidRequest(
                f"deformation.time_points must be an integer from 2 to 1000; got {tp!r}", code="bad-deformation"
            )
        freeze = obj.get("freeze_control_points", False)
        if not isinstance(freeze, bool):
            raise InvalidRequest("deformation.freeze_control_points must be true or false", code="bad-deformation")
        variables = obj.get("momenta_variables", "momenta")
        if variables not in MOMENTA_VARIABLES:
            raise InvalidRequest(
                f"deformation.momenta_variables must be one of {', '.join(MOMENTA_VARIABLES)}; got {variables!r}",
                code="bad-deformation",
            )
        cp = obj.get("control_points", "grid")
        if not isinstance(cp, str):
            try:
                arr = np.asarray(cp, float)
            except (TypeError, ValueError):
                raise InvalidRequest(
                    'deformation.control_points must be "grid" or a list of points', code="bad-deformation"
                ) from None
            if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] not in (2, 3) or not np.all(np.isfinite(arr)):
                raise InvalidRequest(
                    "deformation.control_points must be a non-empty list of finite 2D or 3D points",
                    code="bad-deformation",
                )
            cp = tuple(map(tuple, arr.tolist()))
        elif cp != "grid":
            raise InvalidRequest(
                f'deformation.control_points must be "grid" or a list of points; got {cp!r}', code="bad-deformation"
            )
        assert l is not None  # positive(l) above
        return Deformation(float(l), cp, None if spacing is None else float(spacing), tp, freeze, variables)

    def grid_spacing(self) -> float:
        return self.spacing or math.sqrt(2.0) * self.lengthscale

    def count_points(self, vertices: np.ndarray) -> int:
        """How many control points ``initial_points`` makes for this source (m, d), counted
        without making them; the checks of ``initial_points`` that need no points."""
        extent = float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0
        if self.lengthscale < MIN_RELATIVE_LENGTHSCALE * extent:
            raise InvalidRequest(
                f"deformation.lengthscale {self.lengthscale:g} is under {MIN_RELATIVE_LENGTHSCALE:g} "
                f"of the source's size ({extent:.3g}): a kernel that narrow moves every vertex "
                "alone",
                code="bad-deformation",
            )
        n: float = (
            len(self.control_points) if self.control_points != "grid" else grid_count(vertices, self.grid_spacing())
        )
        if n > MAX_CONTROL_POINTS:
            how = f"a grid of spacing {self.grid_spacing():g} over the source: raise the spacing"
            raise InvalidRequest(
                f"{n:.4g} control points: at most {MAX_CONTROL_POINTS} "
                f"({how if self.control_points == 'grid' else 'give fewer'})",
                code="too-many-control-points",
            )
        return int(n)

    def initial_points(self, vertices: np.ndarray) -> np.ndarray:
        """q0 (n, d) for a source with these vertices (m, d)."""
        d = vertices.shape[1]
        self.count_points(vertices)  # before a grid is built: it could hold billions of points
        if self.control_points == "grid":
            q = regular_grid(vertices, self.grid_spacing())
        else:
            q = np.asarray(self.control_points, float)
            if q.shape[1] != d:
                if q.shape[1] == 3 and d == 2 and not np.any(q[:, 2]):
                    q = q[:, :2]
                else:
                    raise InvalidRequest(
                        f"the control points have {q.shape[1]} coordinates; the shapes are compared in {d}D",
                        code="bad-deformation",
                    )
        return q

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        if self.control_points != "grid":
            out["control_points"] = [list(p) for p in self.control_points]
        out["spacing"] = self.spacing if self.spacing is not None else math.sqrt(2.0) * self.lengthscale
        return out


def check_length(value: float, name: str, code: str) -> float:
    """A length whose square and inverse square are normal float64 (``InvalidRequest``
    naming ``name`` otherwise)."""
    if not LENGTH_RANGE[0] <= value <= LENGTH_RANGE[1]:
        raise InvalidRequest(
            f"{name} {value:g} is outside [{LENGTH_RANGE[0]:g}, {LENGTH_RANGE[1]:g}], where its square and inverse "
            "square are numbers",
            code=code,
        )
    return float(value)


def check_noise_std(sigma: object) -> float:
    """sigma of J = D / sigma^2 + p'Kp: a positive number whose 1 / sigma^2 is a normal
    float64 (``InvalidRequest`` otherwise, before anything runs)."""
    if not positive(sigma):
        raise InvalidRequest(f"noise_std must be a positive number; got {sigma!r}", code="bad-registration")
    if not LENGTH_RANGE[0] <= sigma <= LENGTH_RANGE[1]:
        raise InvalidRequest(
            f"noise_std {sigma:g} is outside [{LENGTH_RANGE[0]:g}, {LENGTH_RANGE[1]:g}]: "
            "1 / noise_std^2 would not be a number",
            code="bad-registration",
        )
    return float(sigma)


def per_object(value: Any, n: int, what: str) -> list[Any]:
    """``value`` for each of a registration's n objects: a list (or tuple) of n, or one value
    for all; ``InvalidRequest`` naming ``what`` (a plural) otherwise."""
    if not isinstance(value, (list, tuple)):
        return [value] * n
    if len(value) != n:
        raise InvalidRequest(
            f"{len(value)} {what} for {n} objects: give one for all, or one an object", code="bad-registration"
        )
    return list(value)


def positive(x: object) -> TypeGuard[int | float]:
    """Whether x is a finite positive number (not a boolean)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _axis_counts(points: np.ndarray, spacing: float) -> list[float]:
    """Grid points along each axis of the bounding box of ``points`` (m, d), as floats (inf
    when the box is too many spacings long for float64)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    with np.errstate(over="ignore"):
        return [
            math.floor(r) + 1.0 if math.isfinite(r := float((b - a) / spacing)) else math.inf for a, b in zip(lo, hi)
        ]


def grid_count(points: np.ndarray, spacing: float) -> float:
    """How many points ``regular_grid(points, spacing)`` holds, counted arithmetically (a
    float: it may be astronomically large, or inf)."""
    if not spacing > 0:
        raise ValueError("the control points' spacing must be positive")
    return math.prod(_axis_counts(points, spacing))


def regular_grid(points: np.ndarray, spacing: float) -> np.ndarray:
    """Control points on a regular grid of ``spacing`` over the bounding box of ``points``
    (m, d), centred in it along each axis (one point at the centre of an axis shorter than
    the spacing): (n, d)."""
    if not spacing > 0:
        raise ValueError("the control points' spacing must be positive")
    if grid_count(points, spacing) > 100 * MAX_CONTROL_POINTS:
        raise ValueError(f"a grid of {grid_count(points, spacing):.3g} points is not built")
    lo, hi = points.min(axis=0), points.max(axis=0)
    axes = []
    for a, b, count in zip(lo, hi, _axis_counts(points, spacing)):
        n = int(count)
        start = 0.5 * (a + b) - 0.5 * (n - 1) * spacing
        axes.append(start + spacing * np.arange(n))
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
