"""What each kind of job holds, with its own fields, and how it is kept in a row of the
store's ``jobs`` table and read back.

A row's columns are shared by every kind: ``rows`` and ``columns`` are the ids of the shapes
the job reads (a matrix's rows and columns; ``[source]`` and ``[target]`` otherwise),
``total_pairs`` the units its progress counts (a matrix's pairs, a distance's one answer, a
registration's or an atlas's iterations; an atlas's ``rows`` are its subjects' ids, every
object's, and its ``columns`` its template's), ``tile_evaluations`` a matrix's tile budget (a distance's cost),
and ``params`` the rest of a kind's fields as JSON, the metric's binding (``BoundMetric``:
the kind and dimension of the shapes) among them. Only this module reads or writes that
encoding (``Job.record``, ``job_of``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from ..compute.matrix import MatrixLayout
from ..domain.deformation import Deformation
from ..domain.errors import ShapeGone
from ..domain.metrics import BoundMetric

LANES = ("compute", "registrations")
JobKind = Literal["matrix", "distance", "registration", "atlas"]


@dataclasses.dataclass(frozen=True)
class MatrixJob:
    """Squared distances between ``rows`` and ``columns`` (None: square over ``rows``)."""

    KIND: ClassVar[str] = "matrix"
    LANE: ClassVar[str] = "compute"

    rows: list[str]
    columns: list[str] | None
    metric: BoundMetric
    tile_evaluations: int

    @property
    def layout(self) -> MatrixLayout:
        return MatrixLayout.build(self.rows, self.columns)

    def record(self) -> dict[str, Any]:
        return _record(self, self.rows, self.columns, self.layout.total_pairs(), self.tile_evaluations, {})

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> MatrixJob:
        return cls(row["rows"], row["columns"], _metric(row), row["tile_evaluations"])


@dataclasses.dataclass(frozen=True)
class DistanceJob:
    """d^2(source, target) with the gradients ``gradient`` asks for: the answer of
    ``POST /distances``, for one that costs ``evaluations`` kernel evaluations."""

    KIND: ClassVar[str] = "distance"
    LANE: ClassVar[str] = "compute"

    source: str
    target: str
    metric: BoundMetric
    gradient: str
    evaluations: int

    def record(self) -> dict[str, Any]:
        return _record(self, [self.source], [self.target], 1, self.evaluations, {"gradient": self.gradient})

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> DistanceJob:
        (source,), (target,) = row["rows"], row["columns"]
        params = row["params"]
        return cls(source, target, _metric(row), params.get("gradient", "source"), row["tile_evaluations"])


@dataclasses.dataclass(frozen=True)
class RegistrationJob:
    """``sources[k]`` registered onto ``targets[k]`` for every object k, all moved by one
    deformation (LDDMM on control points, object k's metric's d^2 over its noise^2 its data
    term), the deformed sources stored as shapes with ``store_result``. ``several``: the
    request named lists (its answer then has a list an object), else one object."""

    KIND: ClassVar[str] = "registration"
    LANE: ClassVar[str] = "registrations"  # minutes to hours each: none holds the matrices queued behind it

    sources: list[str]
    targets: list[str]
    metrics: list[BoundMetric]
    deformation: Deformation
    noise_stds: list[float]
    max_iterations: int
    tolerance: float
    store_result: bool
    several: bool = False

    @property
    def metric(self) -> BoundMetric:
        """The first object's (the one a job's status shows)."""
        return self.metrics[0]

    def record(self) -> dict[str, Any]:
        params: dict[str, Any] = {
            "deformation": self.deformation.to_dict(),
            "noise_std": self.noise_stds if self.several else self.noise_stds[0],
            "max_iterations": self.max_iterations,
            "tolerance": self.tolerance,
            "store_result": self.store_result,
        }
        if self.several:
            params["objects"] = _objects(self.metrics)
        return _record(self, self.sources, self.targets, self.max_iterations, 0, params)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> RegistrationJob:
        p = row["params"]
        several = "objects" in p
        if several:
            metrics = _object_metrics(p["objects"])
            noise = [float(v) for v in p["noise_std"]]
        else:
            metrics, noise = [_metric(row)], [float(p["noise_std"])]
        return cls(
            list(row["rows"]),
            list(row["columns"]),
            metrics,
            Deformation.parse(p["deformation"]),
            noise,
            p["max_iterations"],
            p["tolerance"],
            bool(p.get("store_result")),
            several,
        )


@dataclasses.dataclass(frozen=True)
class AtlasJob:
    """The deterministic atlas of ``subjects`` (each a list of one shape id an object) from
    ``template`` (one id an object; None: the subjects' medoid), object k's metric and
    noise, one deformation a subject from the template; the template stored as shapes
    with ``store_result``. ``several``: the request named subjects of several objects."""

    KIND: ClassVar[str] = "atlas"
    LANE: ClassVar[str] = "registrations"

    subjects: list[list[str]]
    template: list[str] | None
    metrics: list[BoundMetric]
    deformation: Deformation
    noise_stds: list[float]
    max_iterations: int
    tolerance: float
    freeze_template: bool = False
    template_gradient: str = "sobolev"
    sobolev_lengthscale: float | None = None
    orient_template: bool = False
    store_result: bool = False
    several: bool = False

    @property
    def metric(self) -> BoundMetric:
        return self.metrics[0]

    def record(self) -> dict[str, Any]:
        params: dict[str, Any] = {
            "subjects": self.subjects,
            "template": self.template,
            "objects": _objects(self.metrics),
            "deformation": self.deformation.to_dict(),
            "noise_std": self.noise_stds,
            "max_iterations": self.max_iterations,
            "tolerance": self.tolerance,
            "freeze_template": self.freeze_template,
            "template_gradient": self.template_gradient,
            "sobolev_lengthscale": self.sobolev_lengthscale,
            "orient_template": self.orient_template,
            "store_result": self.store_result,
            "several": self.several,
        }
        rows = [i for subject in self.subjects for i in subject]
        return _record(self, rows, list(self.template or []), self.max_iterations, 0, params)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> AtlasJob:
        p = row["params"]
        return cls(
            [list(s) for s in p["subjects"]],
            None if p["template"] is None else list(p["template"]),
            _object_metrics(p["objects"]),
            Deformation.parse(p["deformation"]),
            [float(v) for v in p["noise_std"]],
            p["max_iterations"],
            p["tolerance"],
            bool(p["freeze_template"]),
            p["template_gradient"],
            p["sobolev_lengthscale"],
            bool(p["orient_template"]),
            bool(p["store_result"]),
            bool(p["several"]),
        )


Job = MatrixJob | DistanceJob | RegistrationJob | AtlasJob
KINDS: dict[str, type[MatrixJob] | type[DistanceJob] | type[RegistrationJob] | type[AtlasJob]] = {
    k.KIND: k for k in (MatrixJob, DistanceJob, RegistrationJob, AtlasJob)
}


def lane_of(kind: str) -> str:
    """The queue a job kind waits in (its ``LANE``)."""
    return KINDS[kind].LANE


def job_of(row: dict[str, Any]) -> Job:
    """The typed job of a store row (``Store.get_job``)."""
    return KINDS[row["kind"]].from_row(row)


def _record(
    job: Job, rows: list[str], columns: list[str] | None, total: int, tile_evaluations: int, params: dict[str, Any]
) -> dict[str, Any]:
    """The columns of a job's row (``Store.create_job``'s arguments)."""
    return {
        "kind": job.KIND,
        "metric_key": job.metric.spec.key(),
        "rows": rows,
        "columns": columns,
        "total_pairs": int(total),
        "tile_evaluations": int(tile_evaluations),
        "params": {**params, "bound": job.metric.to_dict()},
    }


def _metric(row: dict[str, Any]) -> BoundMetric:
    bound = row["params"].get("bound")
    if bound is None:  # a job of an earlier version whose shapes were gone when the store was migrated
        raise ShapeGone("a shape of this job is no longer stored (deleted after the job was submitted)")
    return BoundMetric.stored(row["metric_key"], bound["kind"], bound["dim"])


def _objects(metrics: list[BoundMetric]) -> list[dict[str, Any]]:
    """Each object's bound metric as a row's params keep it (``_object_metrics`` reads it)."""
    return [{"metric": m.spec.key(), "bound": m.to_dict()} for m in metrics]


def _object_metrics(objects: list[dict[str, Any]]) -> list[BoundMetric]:
    return [BoundMetric.stored(o["metric"], o["bound"]["kind"], o["bound"]["dim"]) for o in objects]
