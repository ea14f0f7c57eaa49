"""Request and response bodies (api.md), for validation and the OpenAPI document."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from ..domain.deformation import ATLAS_MOMENTA_VARIABLES
from ..domain.metric_schema import Metric
from ..domain.metrics import Gradient
from ..jobs.kinds import JobKind

METRIC_DOC = (
    "The metric: currents (default), normal_cycles or varifold, with its options; "
    "answers echo it with every default filled in"
)
MAX_OBJECTS = 32  # objects of one registration
JobStatusName = Literal["queued", "running", "succeeded", "failed", "cancelled"]
METRIC_EXAMPLE: dict[str, Any] = {"metric": "currents", "kernel": "gaussian", "lengthscale": 1.0, "precision": "single"}


class ShapeRecord(BaseModel):
    id: str
    name: str | None = Field(description="the first name the caller uploaded the shape under (null: none)")
    names: list[str] = Field(
        description="every name the caller uploaded the same geometry under, in order "
        "(owners share stored geometry, never each other's names)"
    )
    kind: Literal["surface", "curve", "points"] = Field(description="points: a weighted point set (a measure)")
    dim: Literal[2, 3] = Field(description="2 for a planar shape (2 columns, or z identically 0)")
    input_dim: Literal[2, 3] = Field(description="coordinate columns of the upload (and of its gradients)")
    n_vertices: int
    n_elements: int
    dropped_elements: int
    diameter: float = Field(
        description="the diagonal of the vertices' bounding box, in the upload's units (GET /lengthscales "
        "suggests lengthscales from it)"
    )
    created_at: str = Field(description="when the caller first uploaded it (UTC, ISO 8601)")


class LengthscaleSuggestion(BaseModel):
    shapes: int = Field(description="how many shapes the suggestion is drawn from")
    median_diameter: float = Field(description="the median of their diameters (1 when there are none)")
    lengthscale: float = Field(description="for the metric: a tenth of the median diameter")
    deformation_lengthscale: float = Field(description="for a registration's or an atlas's deformation: a fifth")


class ShapeList(BaseModel):
    shapes: list[ShapeRecord]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next page; null on the last")


class ShapeArrays(BaseModel):
    """JSON upload: a surface (faces) or a curve (edges)."""

    model_config = ConfigDict(extra="forbid")
    vertices: list[list[float]]
    faces: list[list[int]] | None = None
    edges: list[list[int]] | None = None
    name: str | None = None


class PointArrays(BaseModel):
    """JSON upload: a point set (a measure: metric "measure"), each point weighted (default 1)."""

    model_config = ConfigDict(extra="forbid")
    points: list[list[float]]
    weights: list[float] | None = Field(None, description="one a point, finite and >= 0 (0: dropped)")
    name: str | None = None


class DistanceRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"source": "SOURCE_ID", "target": "TARGET_ID", "metric": METRIC_EXAMPLE, "gradient": "source"}]
        },
    )
    source: str = Field(description="id of a stored shape (from POST /shapes)")
    target: str = Field(description="id of a stored shape of the same kind")
    metric: Metric = Field(..., description=METRIC_DOC, examples=[METRIC_EXAMPLE])
    gradient: Gradient = Field("source", description="which gradients of d^2 to return, one row per uploaded vertex")


class MatrixRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"metric": METRIC_EXAMPLE}]})
    shapes: list[str] | None = Field(
        None,
        description="rows, in order; an id may repeat (its rows are then equal). "
        "Default: every stored shape, if all are of one kind",
    )
    columns: list[str] | None = Field(None, description="columns of a rectangular matrix (default: square)")
    metric: Metric = Field(..., description=METRIC_DOC, examples=[METRIC_EXAMPLE])


class QueryRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"shape": "SHAPE_ID", "among": "all", "metric": METRIC_EXAMPLE, "k": 10}]},
    )
    shape: str = Field(description="id of the stored shape whose nearest neighbours are asked for")
    among: Literal["all"] | Annotated[list[str], Field(min_length=1)] = Field(
        "all",
        description='ids of stored shapes, or "all": every shape of its kind the caller sees '
        "(the shape itself left out)",
    )
    metric: Metric = Field(..., description=METRIC_DOC, examples=[METRIC_EXAMPLE])
    k: int = Field(10, ge=1, le=10_000, description="how many of the nearest, in ascending order")


class Neighbour(BaseModel):
    id: str
    name: str = Field(description="the shape's names joined by ' | ' (its id if it has none)")
    squared_distance: float
    error_bound: float = Field(description="as a matrix entry's (spectral: the rigorous part)")
    error_estimate: float | None = Field(description="spectral only: the NUFFT's estimated error")


class QueryResponse(BaseModel):
    shape: str
    metric: dict[str, Any]
    method: Literal["exact", "spectral"] = Field(description="which computed the distances")
    results: list[Neighbour] = Field(description="the k nearest (fewer if there are fewer), ascending")


class DeformationModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    lengthscale: float = Field(
        ...,
        gt=0,
        description="l_V of K(x, y) = exp(-|x - y|^2 / (2 l_V^2)) (Deformetrica's kernel width is sqrt(2) l_V)",
    )
    control_points: Literal["grid"] | list[list[float]] = Field(
        "grid", description='"grid": a regular grid over the source\'s bounding box; or the points (n, d)'
    )
    spacing: float | None = Field(None, gt=0, description="of the grid; default sqrt(2) l_V")
    time_points: int = Field(20, ge=2, le=1000, description="of the shooting over [0, 1] (midpoint rule)")
    freeze_control_points: bool = Field(False, description="optimise the momenta only")
    momenta_variables: Literal["momenta", "whitened", "smoothed"] = Field(
        "momenta",
        description="what L-BFGS-B works on: p0 itself; z = K^(1/2) p0 (whitened: p0' K p0 = |z|^2); "
        "or z = K^(-1/2) p0 (smoothed: steps along K g, Deformetrica's Sobolev gradient); docs/registration.md",
    )


class AtlasDeformationModel(DeformationModel):
    momenta_variables: Literal["momenta", "whitened", "smoothed"] = Field(
        ATLAS_MOMENTA_VARIABLES,
        description="as a registration's, but whitened by default: on the 73 hippocampi of the tests it met the "
        "tolerance in two thirds of the momenta's time, at a lower J (docs/atlas.md)",
    )


REGISTRATION_EXAMPLE: dict[str, Any] = {
    "source": "SOURCE_ID",
    "target": "TARGET_ID",
    "metric": {"metric": "currents", "lengthscale": 21.2},
    "deformation": {"lengthscale": 28.3},
    "noise_std": 0.01,
    "max_iterations": 100,
}


class RegistrationRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [REGISTRATION_EXAMPLE]})
    source: str | Annotated[list[str], Field(min_length=1, max_length=MAX_OBJECTS)] = Field(
        description="id of the stored shape to deform; or the ids of several objects, moved by one deformation"
    )
    target: str | Annotated[list[str], Field(min_length=1, max_length=MAX_OBJECTS)] = Field(
        description="id of a stored shape of the same kind; with several objects, a list as long (k onto k)"
    )
    metric: Metric | Annotated[list[Metric], Field(min_length=1, max_length=MAX_OBJECTS)] = Field(
        ...,
        description=METRIC_DOC + "; its d^2 is the data term D (several objects: one for all, or one an object)",
        examples=[METRIC_EXAMPLE],
    )
    deformation: DeformationModel
    noise_std: (
        Annotated[float, Field(gt=0)]
        | Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=1, max_length=MAX_OBJECTS)]
    ) = Field(
        1.0,
        description="sigma of J = D / sigma^2 + p0' K(q0, q0) p0 (several objects: "
        "J = sum_k D_k / sigma_k^2 + p0' K p0, one sigma for all or one an object)",
    )
    max_iterations: int = Field(100, ge=1, le=100_000, description="of L-BFGS")
    tolerance: float = Field(
        1e-4,
        ge=0,
        lt=1,
        description="stop when J decreases by less than this, relatively "
        "(Deformetrica's default convergence tolerance)",
    )
    store_result: bool = Field(False, description="store the deformed source as a shape (its id in the result)")


ATLAS_EXAMPLE: dict[str, Any] = {
    "subjects": ["SUBJECT_1", "SUBJECT_2", "SUBJECT_3"],
    "template": "TEMPLATE_ID",
    "metric": {"metric": "currents", "lengthscale": 20},
    "deformation": {"lengthscale": 20, "time_points": 11},
    "noise_std": 1.0,
    "freeze_control_points": True,
}
MAX_SUBJECTS = 10_000


class AtlasRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [ATLAS_EXAMPLE]})
    subjects: (
        Annotated[list[str], Field(min_length=1, max_length=MAX_SUBJECTS)]
        | Annotated[
            list[Annotated[list[str], Field(min_length=1, max_length=MAX_OBJECTS)]],
            Field(min_length=1, max_length=MAX_SUBJECTS),
        ]
    ) = Field(description="ids of the subjects' shapes; or, a subject of several objects, a list of ids each")
    template: str | Annotated[list[str], Field(min_length=1, max_length=MAX_OBJECTS)] = Field(
        "medoid",
        description='the starting template: a shape id (a list, one an object), or "medoid": the subject with '
        "the least sum of sum_k D_k / sigma_k^2 to the others",
    )
    metric: Metric | Annotated[list[Metric], Field(min_length=1, max_length=MAX_OBJECTS)] = Field(
        ..., description=METRIC_DOC + "; one for all objects or one an object", examples=[METRIC_EXAMPLE]
    )
    deformation: AtlasDeformationModel
    noise_std: (
        Annotated[float, Field(gt=0)]
        | Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=1, max_length=MAX_OBJECTS)]
    ) = Field(
        1.0, description="sigma_k of J = sum_i [sum_k D_ik / sigma_k^2 + p_i' K p_i]: one for all or one an object"
    )
    max_iterations: int = Field(100, ge=1, le=100_000, description="of L-BFGS")
    tolerance: float = Field(1e-4, ge=0, lt=1, description="stop when J decreases by less than this, relatively")
    freeze_template: bool = Field(False, description="optimise the momenta (and control points) only")
    freeze_control_points: bool | None = Field(
        None, description="the same as deformation.freeze_control_points (this one wins where both are given)"
    )
    template_gradient: Literal["sobolev", "plain"] = Field(
        "sobolev",
        description="sobolev: the template moves by S a, S a Gaussian of sobolev_lengthscale / sqrt(2) (S S ~ K_s): "
        "its steps Deformetrica's Sobolev-smoothed ones (docs/atlas.md); plain: by a itself",
    )
    sobolev_lengthscale: float | None = Field(
        None, gt=0, description="of the Sobolev kernel K_s; default the deformation's lengthscale"
    )
    orient_template: bool = Field(
        False,
        description="flip the template objects that an oriented metric finds oriented against most subjects "
        "(the result's orientation says which; without this it is only reported)",
    )
    store_result: bool = Field(False, description="store the template as a shape (its id in the result)")


class AtlasSubject(BaseModel):
    data_term: float = Field(description="sum_k D_ik")
    data_terms: list[float] | None = Field(None, description="several objects: each D_ik")
    regularity: float = Field(description="p_i' K(q, q) p_i")
    deformed_vertices: list[list[float]] | list[list[list[float]]] = Field(
        description="the template flowed onto the subject (several objects: one an object)"
    )


class AtlasOrientation(BaseModel):
    object: int
    orientation: Literal["with", "against", "not-compared"] = Field(
        description="against: most subjects are nearer the flipped template (an oriented metric)"
    )
    subjects_against: int
    flipped: bool | None = Field(None, description="with orient_template: whether it was flipped")


class ModeMesh(BaseModel):
    sd: float = Field(description="standard deviations along the mode")
    vertices: list[list[list[float]]] = Field(description="one (m_k, d) array a template object")


class Mode(BaseModel):
    mode: int
    explained_variance: float
    sd: float = Field(description="the mode's standard deviation, sqrt(eigenvalue / (N - 1))")
    direction: list[list[float]] = Field(description="momenta (n, d) of unit norm p' K(q, q) p")
    meshes: list[ModeMesh]


class AtlasModes(BaseModel):
    explained_variance: list[float] = Field(description="each mode's fraction of the total variance, descending")
    eigenvalues: list[float]
    sd: list[float]
    scores: list[list[float]] = Field(description="(subjects, modes): each subject's coordinate on each mode")
    steps: list[float] = Field(description="the standard deviations each mode's meshes are shot to")
    modes: list[Mode] = Field(description="the first modes as momenta and meshes (the template shot along them)")


class AtlasResult(BaseModel):
    """An atlas job's result (``GET /jobs/{id}/result``)."""

    subjects: list[AtlasSubject]
    template_vertices: list[list[float]] | list[list[list[float]]]
    template_elements: list[list[int]] | list[list[list[int]]] = Field(
        description="the template's faces or edges (several objects: one list an object), which the deformed "
        "templates and the modes' meshes share"
    )
    J: float
    data_term: float = Field(description="sum_i sum_k D_ik")
    weighted_data_term: float = Field(description="sum_i sum_k D_ik / sigma_k^2")
    regularity: float = Field(description="sum_i p_i' K p_i")
    control_points: list[list[float]]
    momenta: list[list[list[float]]] = Field(description="(subjects, n, d)")
    orientation: list[AtlasOrientation]
    history: list[RegistrationStep]
    iterations: int
    evaluations: int
    converged: bool
    message: str
    elapsed_s: float
    statistics: AtlasModes
    subject_ids: list[str] | list[list[str]]
    template_ids: str | list[str] = Field(description="the template it started from (a list an object with several)")
    metric: dict[str, Any] | list[dict[str, Any]]
    deformation: dict[str, Any]
    noise_std: float | list[float]
    template_shape_id: str | list[str] | None = Field(None, description="with store_result: the template's id")


class ShapeRef(BaseModel):
    id: str
    name: str


class MatrixSummary(BaseModel):
    """A square matrix's population statistics without deformations."""

    medoid: ShapeRef = Field(description="the shape with the least sum of squared distances to the others")
    sums_of_squared_distances: list[float]
    explained_variance: list[float] = Field(description="kernel PCA of the currents: fractions, descending")
    eigenvalues: list[float]
    scores: list[list[float]] = Field(description="(shapes, components)")
    nearest: list[list[ShapeRef]] = Field(description="each shape's nearest others, ascending")
    labels: list[str]


class DistanceResponse(BaseModel):
    source: str
    target: str
    metric: dict[str, Any]
    squared_distance: float
    distance: float
    source_gradient: list[list[float]] | None
    target_gradient: list[list[float]] | None
    error_bound: float = Field(
        description="a computed bound on |squared_distance - exact| from float rounding and, with a tolerance, "
        "the pairs left out"
    )
    source_gradient_error_bound: float | None = Field(
        None,
        description="with source_gradient: a bound on every row's |error| (Euclidean norm) from the pairs a "
        "tolerance left out, at most tolerance x the largest row (0 without a tolerance; float rounding apart)",
    )
    target_gradient_error_bound: float | None = Field(None, description="the same for target_gradient")
    precision_used: Literal["single", "double"] = Field(description="the precision the answer was computed in")
    method: Literal["exact", "spectral"] = Field(
        description="which computed it: the pair sums, or (metric method spectral) the shapes' Fourier coefficients"
    )
    error_estimate: float | None = Field(
        None,
        description="spectral only: the NUFFT's estimated error of squared_distance (an estimate, not a bound; "
        "error_bound holds the rigorous part)",
    )
    elapsed_ms: float


class RegistrationStep(BaseModel):
    iteration: int
    J: float
    data_term: float
    regularity: float
    elapsed_s: float


class RegistrationResult(BaseModel):
    """A registration job's result (``GET /jobs/{id}/result``)."""

    model_config = ConfigDict(extra="forbid")

    source: str
    target: str
    metric: dict[str, Any]
    deformation: dict[str, Any] = Field(description="the deformation asked for, its defaults filled in")
    noise_std: float
    J: float = Field(description="data_term / noise_std^2 + regularity at the optimum")
    data_term: float
    regularity: float
    control_points: list[list[float]] = Field(description="q0 (n, d)")
    momenta: list[list[float]] = Field(description="p0 (n, d)")
    deformed_vertices: list[list[float]] = Field(description="the flowed source, in upload order and columns")
    history: list[RegistrationStep] = Field(description="per iteration, 0 the start")
    iterations: int
    evaluations: int
    converged: bool
    message: str
    elapsed_s: float
    shape_id: str | None = Field(None, description="with store_result: the deformed shape's id")


class JobLinks(BaseModel):
    self: str
    result: str


class JobAccepted(BaseModel):
    job_id: str
    status: str
    links: JobLinks


def job_accepted(job_id: str) -> JSONResponse:
    """The 202 answer to a job just queued: its id, status and links, Location its status."""
    links = {"self": f"/jobs/{job_id}", "result": f"/jobs/{job_id}/result"}
    return JSONResponse(
        {"job_id": job_id, "status": "queued", "links": links}, status_code=202, headers={"Location": links["self"]}
    )


class DeviceModel(BaseModel):
    platform: str
    name: str
    version: str
    compute_units: int


class JobsHealth(BaseModel):
    runner: Literal["running", "dead"] = Field(description="the background threads that run jobs")
    queued: int = Field(description="jobs waiting for the runner")


class QueueHealth(BaseModel):
    waiting: int = Field(description="distances waiting for the device")
    limit: int = Field(description="CURRENTS_MAX_QUEUED: beyond it /distances answers 503")
    dropped: int = Field(description="distances dropped because their client went away while they waited")


class KernelsHealth(BaseModel):
    warm_up: Literal["off", "building", "done", "failed"] = Field(
        description="the start-up's kernel builds (CURRENTS_WARM_KERNELS): the stored shapes' default metrics, "
        "then the registrations' kernels; failed: a build failed, which the first request needing it reports"
    )


class Health(BaseModel):
    status: Literal["ok", "unhealthy"]
    device: DeviceModel
    jobs: JobsHealth
    queue: QueueHealth
    kernels: KernelsHealth
    versions: dict[str, str]


# ------------------------------------------------------------ jobs


class Progress(BaseModel):
    done_pairs: int = Field(description="pairs done")
    total_pairs: int = Field(description="distinct pairs of distinct shapes the matrix needs")
    fraction: float


class IterationProgress(BaseModel):
    iteration: int = Field(description="iterations done (at the end: those the optimiser took)")
    max_iterations: int
    fraction: float = Field(description="iteration / max_iterations; 1 once the job succeeded")


class RegistrationProgress(BaseModel):
    iteration: int
    J: float
    data_term: float
    regularity: float
    elapsed_s: float


class JobStatus(BaseModel):
    job_id: str
    kind: JobKind
    status: JobStatusName
    progress: Progress | IterationProgress = Field(
        description="a matrix's or distance's pairs, a registration's iterations"
    )
    registration: RegistrationProgress | None = Field(
        None, description="a registration's latest iteration (null before its first and for other jobs)"
    )
    eta_s: float | None = Field(description="seconds left at the rate measured since the job started running")
    error: str | None
    metric: dict[str, Any]
    n_rows: int
    n_columns: int
    created_at: str
    updated_at: str


class JobList(BaseModel):
    jobs: list[JobStatus]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next page; null on the last")


class MatrixResult(BaseModel):
    rows: list[str]
    columns: list[str]
    row_labels: list[str] = Field(description="each row's shape names joined by ' | ' (its id if it has none)")
    column_labels: list[str]
    squared_distances: list[list[float | None]] = Field(description="null only in a partial result")
    error_bounds: list[list[float | None]] = Field(
        description="bounds on |squared_distance - exact| from float rounding (null where unknown)"
    )
    distances: list[list[float | None]]
    error_estimates: list[list[float | None]] | None = Field(
        None,
        description="spectral only: the NUFFT's estimated error of each entry (an estimate, not a bound; "
        "error_bounds holds the rigorous part)",
    )
    metric: dict[str, Any]
    method: Literal["exact", "spectral"] = Field(description="which computed the matrix (the metric's method)")
    partial: bool


class Embedding(BaseModel):
    labels: list[str]
    coordinates: list[list[float]] = Field(description="(n, 2) classical MDS of the distances")
    stress: float = Field(description="sqrt(sum (d_ij - |x_i - x_j|)^2 / sum d_ij^2)")
