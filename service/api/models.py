"""Request and response bodies (api.md), for validation and the OpenAPI document."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

METRIC_DOC = (
    "Metric object: {metric: currents|normal_cycles|varifold, kernel: gaussian|cauchy, "
    "lengthscale: number or list (required), orientation, normal_lengthscale, normalization, "
    "quadrature, precision: single|double}. Answers echo it with every default filled in."
)


class ShapeRecord(BaseModel):
    id: str
    name: str | None = Field(description="the first name the shape was uploaded under")
    names: list[str] = Field(description="every name the same geometry was uploaded under, in order")
    kind: Literal["surface", "curve"]
    dim: Literal[2, 3] = Field(description="2 for a planar shape (2 columns, or z identically 0)")
    input_dim: Literal[2, 3] = Field(description="coordinate columns of the upload (and of its gradients)")
    n_vertices: int
    n_elements: int
    dropped_elements: int
    created_at: str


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


class DistanceRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source: str
    target: str
    metric: dict[str, Any] = Field(..., description=METRIC_DOC)
    gradient: Literal["none", "source", "both"] = "source"


class DistanceResponse(BaseModel):
    source: str
    target: str
    metric: dict[str, Any]
    squared_distance: float
    distance: float
    source_gradient: list[list[float]] | None
    target_gradient: list[list[float]] | None
    elapsed_ms: float


class DeviceModel(BaseModel):
    platform: str
    name: str
    version: str
    compute_units: int


class Health(BaseModel):
    status: Literal["ok"]
    device: DeviceModel
    versions: dict[str, str]
