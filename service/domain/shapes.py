"""Shapes: triangle meshes, polylines and weighted point sets, validated, with their
degenerate elements (and weightless points) dropped.

A ``Shape`` is immutable once built (its arrays are read-only); what is derived from it (the
discrete representations of ``geometry``, its embedding in 3D) is computed on first use and
kept on it through ``Shape.cached``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from .errors import ShapeError

T = TypeVar("T")

# coordinates whose squares (areas) and products of areas float64 holds
COORDINATE_RANGE = (1e-75, 1e75)

# relative size below which a face is taken as having zero area: |e1 x e2| <= tol |e1| |e2|
DEGENERATE_SINE = 1e-12


@dataclasses.dataclass(eq=False)
class Shape:
    """A surface (triangles), a curve (edges) or a weighted point set (a measure) in 2D or 3D.

    Attributes
    ----------
    vertices : (n, dim) float64
        Coordinates; ``dim`` is 2 for planar input (2 columns, or a z column of zeros).
    elements : (m, 3), (m, 2) or (n, 1) int64
        Faces of a surface or edges of a curve, indices into ``vertices``; a point set's
        elements are its points, each its own vertex (``arange(n)[:, None]``).
    kind : "surface" | "curve" | "points"
    input_dim : int
        Number of coordinate columns as uploaded (gradients are returned with as many).
    dropped : int
        Zero-area faces / zero-length edges / zero-weight points removed at ingestion.
    weights : (n,) float64 or None
        A point set's positive weights (its measure's masses); None for other kinds.
    """

    vertices: np.ndarray
    elements: np.ndarray
    kind: str
    input_dim: int
    dropped: int = 0
    name: str | None = None
    weights: np.ndarray | None = None
    _cache: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False)
    # what depends on the elements alone, shared by the shapes ``moved`` from this one
    _topology: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for field in ("vertices", "elements", "weights"):
            if getattr(self, field) is None:
                continue
            a = getattr(self, field).view()
            a.flags.writeable = False  # shared by every cached representation
            object.__setattr__(self, field, a)

    def cached(self, key: str, compute: Callable[[], T]) -> T:
        """What ``compute()`` derives from this shape, computed once and kept on it."""
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = compute()
        return hit

    def cached_topology(self, key: str, compute: Callable[[], T]) -> T:
        """What ``compute()`` derives from the elements alone (not the vertices' places),
        computed once for this shape and every shape ``moved`` from it."""
        hit = self._topology.get(key)
        if hit is None:
            hit = self._topology[key] = compute()
        return hit

    def moved(self, vertices: np.ndarray, input_dim: int | None = None) -> Shape:
        """This shape's elements on other vertices (n_vertices, dim): a registration's
        flowed source, sharing what depends on the elements alone (``input_dim``: the
        columns its gradients take, by default this shape's)."""
        dim = self.input_dim if input_dim is None else input_dim
        out = Shape(vertices, self.elements, self.kind, dim, self.dropped, self.name, self.weights)
        out._topology = self._topology
        return out

    @property
    def dim(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def diameter(self) -> float:
        """The diagonal of the vertices' bounding box (``diameter_of``)."""
        return diameter_of(self.vertices)

    @property
    def n_elements(self) -> int:
        return int(self.elements.shape[0])

    @property
    def faces(self) -> np.ndarray | None:
        return self.elements if self.kind == "surface" else None

    @property
    def edges(self) -> np.ndarray | None:
        return self.elements if self.kind == "curve" else None

    @property
    def box(self) -> np.ndarray:
        """(2, dim) the vertices' lowest and highest coordinates (``box_of``)."""
        return self.cached("box", lambda: box_of(self.vertices))

    def load(self) -> Shape:
        """The shape itself (an ``Outline`` reads its shape)."""
        return self

    def content_hash(self) -> str:
        """Hex digest of the canonical arrays: the same geometry gives the same id."""
        return self.cached("content-hash", self._digest)

    def same_content(self, other: Shape) -> bool:
        """Whether ``other`` has this shape's content hash, from the arrays themselves: a
        few comparisons where they plainly differ, no hash of a shape that moves at every
        evaluation of a registration."""
        if other is self:
            return True
        if (self.kind, self.dim, self.input_dim) != (other.kind, other.dim, other.input_dim):
            return False
        if self.vertices.shape != other.vertices.shape or self.elements.shape != other.elements.shape:
            return False
        if (self.weights is None) != (other.weights is None):
            return False

        def digested(a: np.ndarray, dtype: str) -> bytes:  # what _digest hashes
            return np.ascontiguousarray(a, dtype).tobytes()

        pairs = [(self.vertices, other.vertices, "<f8"), (self.elements, other.elements, "<i8")]
        if self.weights is not None and other.weights is not None:
            pairs.append((self.weights, other.weights, "<f8"))
        return all(digested(a, t) == digested(b, t) for a, b, t in pairs)

    def _digest(self) -> str:
        h = hashlib.sha256()
        h.update(f"{self.kind}:{self.dim}:{self.input_dim}:".encode())
        h.update(np.ascontiguousarray(self.vertices, "<f8").tobytes())
        h.update(np.ascontiguousarray(self.elements, "<i8").tobytes())
        if self.weights is not None:
            h.update(b"weights:" + np.ascontiguousarray(self.weights, "<f8").tobytes())
        return h.hexdigest()

    def full_gradient(self, grad: np.ndarray) -> np.ndarray:
        """(n, d) gradient in the comparison's dimension d -> (n, input_dim), the columns
        of the upload.

        A planar shape uploaded with a zero z column and compared in 2D gets a zero z
        column, which is the exact derivative (the metrics are even under z -> -z); one
        uploaded with 2 columns and compared in 3D gets the x and y columns only.
        """
        d = grad.shape[1]
        if self.input_dim == d:
            return grad
        if self.input_dim < d:
            return np.ascontiguousarray(grad[:, : self.input_dim])
        out = np.zeros((grad.shape[0], self.input_dim))
        out[:, :d] = grad
        return out

    def embedded(self, dim: int) -> Shape:
        """This shape in ``dim`` coordinates: a planar shape in 3D lies at z = 0. The
        same object when it already has ``dim`` columns; kept on the shape once built."""
        if dim == self.dim:
            return self
        if dim < self.dim:
            raise ValueError(f"a {self.dim}D shape cannot be compared in {dim}D")

        def embed() -> Shape:
            v = np.zeros((self.n_vertices, dim))
            v[:, : self.dim] = self.vertices
            return Shape(
                vertices=v,
                elements=self.elements,
                kind=self.kind,
                input_dim=self.input_dim,
                dropped=self.dropped,
                name=self.name,
                weights=self.weights,
            )

        return self.cached(f"embedded-{dim}d", embed)


MAX_NAME = 256  # characters of a shape's name


def check_name(name: object) -> str:
    """A shape's name: a string of at most MAX_NAME printable characters."""
    if not isinstance(name, str):
        raise ShapeError("bad-name", f"name must be a string; got {type(name).__name__}")
    if len(name) > MAX_NAME:
        raise ShapeError("bad-name", f"name is {len(name)} characters long, more than the limit of {MAX_NAME}")
    if not name.isprintable():
        raise ShapeError("bad-name", "name holds control characters (a name is one printable line)")
    return name


def _as_vertices(vertices: ArrayLike) -> np.ndarray:
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError("bad-array", f"vertices must be an array of numbers: {exc}") from None
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise ShapeError(
            "wrong-dimension",
            f"vertices must be an (n, 2) or (n, 3) array, got shape {tuple(v.shape)}",
        )
    if v.shape[0] == 0:
        raise ShapeError("empty", "the shape has no vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        more = f" (and {idx.size - 1} more)" if idx.size > 1 else ""
        raise ShapeError("non-finite", f"vertex {idx[0]} has a non-finite coordinate (NaN or infinity){more}")
    big = float(np.abs(v).max())
    if big > COORDINATE_RANGE[1]:
        raise ShapeError(
            "out-of-range",
            f"coordinates must be at most {COORDINATE_RANGE[1]:g} in magnitude (areas "
            f"and their products must stay within float64); the largest is {big:g}",
        )
    if 0 < big < COORDINATE_RANGE[0]:
        raise ShapeError(
            "out-of-range",
            f"the shape is smaller than float64 can hold its areas' products: "
            f"its largest coordinate is {big:g}, at least {COORDINATE_RANGE[0]:g} is needed; "
            "rescale it",
        )
    return v


def _as_indices(name: str, cells: ArrayLike, width: int, n_vertices: int) -> np.ndarray:
    try:
        a = np.asarray(cells)
        if a.size == 0:
            a = a.reshape(0, width)
        if a.dtype.kind not in "iu":
            f = a.astype(np.float64)
            if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
                raise ShapeError("bad-array", f"{name} must hold integer vertex indices")
            a = f.astype(np.int64)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ShapeError):
            raise
        raise ShapeError("bad-array", f"{name} must be an array of integer vertex indices: {exc}") from None
    if a.ndim != 2 or a.shape[1] != width:
        raise ShapeError("wrong-dimension", f"{name} must be an (m, {width}) array, got shape {tuple(a.shape)}")
    a = a.astype(np.int64)
    if a.size and a.min() < 0:
        i = int(np.flatnonzero((a < 0).any(axis=1))[0])
        raise ShapeError("negative-index", f"{name[:-1]} {i} has a negative vertex index {int(a[i].min())}")
    if a.size and a.max() >= n_vertices:
        i = int(np.flatnonzero((a >= n_vertices).any(axis=1))[0])
        raise ShapeError(
            "index-out-of-range",
            f"{name[:-1]} {i} refers to vertex {int(a[i].max())}, but there are only "
            f"{n_vertices} vertices (indices start at 0)",
        )
    return a


_CHUNK = 1 << 18  # elements per slice of the degenerate check: its temporaries stay small


def degenerate_mask(vertices: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """(m,) bool: faces of zero area (to ``DEGENERATE_SINE``) or edges of zero length,
    relative to each element's own size (a mesh in nanometres or in light-years alike)."""
    big = float(np.abs(vertices).max())
    # by a power of two (exact), so that products neither overflow nor underflow
    x = vertices * 2.0 ** -np.frexp(big)[1] if big > 0 else vertices
    if len(elements) > _CHUNK:  # slices, so that a large mesh does not cost 10 copies of itself
        return np.concatenate([_degenerate(x, elements[k : k + _CHUNK]) for k in range(0, len(elements), _CHUNK)])
    return _degenerate(x, elements)


def _degenerate(x: np.ndarray, elements: np.ndarray) -> np.ndarray:
    if elements.shape[1] == 2:
        t = x[elements[:, 1]] - x[elements[:, 0]]
        return np.asarray(~(np.abs(t) > 0).any(axis=1))
    e1 = x[elements[:, 1]] - x[elements[:, 0]]
    e2 = x[elements[:, 2]] - x[elements[:, 0]]
    if x.shape[1] == 2:
        cross = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    else:
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    return np.asarray(~(cross > DEGENERATE_SINE * scale))


def from_arrays(
    vertices: ArrayLike, faces: ArrayLike | None = None, edges: ArrayLike | None = None, name: str | None = None
) -> Shape:
    """Build a validated shape from a vertex array and either faces or edges.

    Parameters
    ----------
    vertices : (n, 2) or (n, 3) array_like of float
    faces : (m, 3) array_like of int, optional
    edges : (m, 2) array_like of int, optional

    Raises
    ------
    ShapeError
        With ``code`` one of: bad-array, wrong-dimension, empty, non-finite, mixed-elements,
        no-elements, negative-index, index-out-of-range.
    """
    v = _as_vertices(vertices)
    has_faces = faces is not None and np.size(faces) > 0
    has_edges = edges is not None and np.size(edges) > 0
    if has_faces and has_edges:
        raise ShapeError(
            "mixed-elements",
            "the shape has both faces and edges: give a surface (faces) or a curve (edges), not both",
        )
    if not has_faces and not has_edges:
        raise ShapeError("no-elements", "the shape has no faces and no edges")
    kind = "surface" if has_faces else "curve"
    given = faces if has_faces else edges
    assert given is not None
    cells = _as_indices("faces" if has_faces else "edges", given, 3 if has_faces else 2, v.shape[0])

    input_dim = v.shape[1]
    if input_dim == 3 and not np.any(v[:, 2]):
        v = v[:, :2]  # planar input stored with z = 0
    v = np.ascontiguousarray(v)

    bad = degenerate_mask(v, cells)
    dropped = int(bad.sum())
    if dropped == cells.shape[0]:
        what = "faces have zero area" if kind == "surface" else "edges have zero length"
        raise ShapeError("no-elements", f"all {dropped} {what}: nothing is left to compare")
    cells = np.ascontiguousarray(cells[~bad])
    return Shape(vertices=v, elements=cells, kind=kind, input_dim=input_dim, dropped=dropped, name=name)


def from_points(vertices: ArrayLike, weights: ArrayLike | None = None, name: str | None = None) -> Shape:
    """Build a validated point set (a measure: kind "points") from vertices (n, 2) or (n, 3)
    and their weights (n,) (default: 1 each). Weights must be finite and not negative;
    points of weight 0 are dropped and counted in ``dropped``.

    Raises
    ------
    ShapeError
        With ``code`` one of: bad-array, wrong-dimension, empty, non-finite, out-of-range,
        bad-weights, no-elements.
    """
    v = _as_vertices(vertices)
    if weights is None:
        w = np.ones(v.shape[0])
    else:
        try:
            w = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ShapeError("bad-weights", f"weights must be an array of numbers: {exc}") from None
        if w.shape != (v.shape[0],):
            raise ShapeError(
                "bad-weights", f"{v.shape[0]} points need {v.shape[0]} weights, one a point; got shape {tuple(w.shape)}"
            )
        bad = np.flatnonzero(~np.isfinite(w) | (w < 0))
        if bad.size:
            first = float(w[bad[0]])
            raise ShapeError("bad-weights", f"weight {bad[0]} is {first!r}: weights are finite and at least 0")
        if float(w.max()) > COORDINATE_RANGE[1]:
            raise ShapeError(
                "bad-weights", f"weights must be at most {COORDINATE_RANGE[1]:g}; the largest is {float(w.max()):g}"
            )
    keep = w > 0
    dropped = int((~keep).sum())
    if dropped == v.shape[0]:
        raise ShapeError("no-elements", f"all {dropped} points have weight 0: nothing is left to compare")
    v, w = v[keep], w[keep]
    input_dim = v.shape[1]
    if input_dim == 3 and not np.any(v[:, 2]):
        v = v[:, :2]  # planar input stored with z = 0
    v, w = np.ascontiguousarray(v), np.ascontiguousarray(w)
    elements = np.arange(v.shape[0], dtype=np.int64)[:, None]
    return Shape(v, elements, "points", input_dim, dropped, name, w)


def with_vertices(shape: Shape, vertices: ArrayLike, name: str | None = None) -> Shape:
    """A validated shape with ``shape``'s faces or edges (or weights) on other vertices
    (n, d) (a deformed copy)."""
    if shape.kind == "points":
        return from_points(vertices, shape.weights, name)
    cells = {"faces" if shape.kind == "surface" else "edges": shape.elements}
    return from_arrays(vertices, name=name, **cells)


# a suggested lengthscale as a fraction of the shapes' median diameter: the metric's resolves
# details of a tenth of a shape (Deformetrica's tutorials: 5-10%), the deformation's moves
# regions of a fifth of it as one (docs/metrics.md, "Choosing a lengthscale")
METRIC_FRACTION = 0.1
DEFORMATION_FRACTION = 0.2


@dataclasses.dataclass(frozen=True, eq=False)
class Outline:
    """A stored shape as its record describes it, without its geometry: what choosing a
    matrix's method and the spectral path need of a shape whose coefficients are kept.
    ``load()`` reads the shape where more is needed; ``content_hash()`` is the id (the
    store's prefix of the shape's)."""

    id: str
    kind: str
    dim: int
    n_elements: int
    box: np.ndarray  # (2, dim) the vertices' lowest and highest coordinates
    load: Callable[[], Shape]

    def content_hash(self) -> str:
        return self.id


def box_of(vertices: np.ndarray) -> np.ndarray:
    """(2, d) the lowest and highest coordinates of vertices (n, d); zeros without vertices."""
    if not len(vertices):
        return np.zeros((2, vertices.shape[1]))
    return np.stack([vertices.min(axis=0), vertices.max(axis=0)])


def diameter_of(vertices: np.ndarray) -> float:
    """The diagonal of the bounding box of vertices (n, d): a shape's size, from which a
    lengthscale is suggested (``suggested_lengthscales``); 0 without vertices."""
    return float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0


def suggested_lengthscales(diameters: list[float]) -> dict[str, float]:
    """The metric's and the deformation's suggested lengthscales from the shapes' diameters
    (their median, so that one odd shape does not set the scale of a collection)."""
    positive = [d for d in diameters if d > 0]
    median = float(np.median(positive)) if positive else 1.0
    return {
        "median_diameter": median,
        "lengthscale": METRIC_FRACTION * median,
        "deformation_lengthscale": DEFORMATION_FRACTION * median,
    }
