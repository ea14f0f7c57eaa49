"""A Python client of the HTTP service, on httpx: shapes in (files, trimesh meshes, arrays),
distances and labelled matrices out as numpy arrays.

    from service import Client

    c = Client("http://127.0.0.1:8000")          # api_key defaults to $CURRENTS_API_KEY
    a = c.upload("sub-01.vtk")                     # its record; ids, records and paths are shapes alike
    r = c.distance(a, "sub-02.vtk", {"lengthscale": 5.0})  # r.squared_distance, r.source_gradient (n, d)
    m = c.matrix([a, b, a], {"lengthscale": 5.0})  # m.squared_distances (3, 3), m.row_labels, m.to_pandas()

Every error the service answers raises ``ServiceError`` with its status, code and detail.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from ..domain.results import LabelledMatrix


class ServiceError(Exception):
    """A problem the service answered with: ``status`` (HTTP), ``code`` (the last part of
    the problem's type), ``detail`` (what is wrong), and the whole ``problem`` body."""

    def __init__(self, status: int, code: str, detail: str, problem: dict):
        super().__init__(f"{status} {code}: {detail}")
        self.status, self.code, self.detail, self.problem = status, code, detail, problem


@dataclasses.dataclass
class Distance:
    """The answer of POST /distances, gradients as (n, d) float64 arrays (or None)."""

    squared_distance: float
    distance: float
    error_bound: float
    precision_used: str
    source_gradient: np.ndarray | None
    target_gradient: np.ndarray | None
    metric: dict
    raw: dict
    # bounds on every gradient row's error from what a tolerance left out (None: no gradient)
    source_gradient_error_bound: float | None = None
    target_gradient_error_bound: float | None = None


@dataclasses.dataclass
class Matrix(LabelledMatrix):
    """A matrix job's result (``LabelledMatrix``: squared distances and error bounds as
    arrays, ids and labels, ``to_pandas()``), with the job's id."""

    job_id: str = ""


@dataclasses.dataclass
class Registration:
    """A registration job's result: J and its terms, ``control_points`` and ``momenta``
    (n_cp, d) arrays, ``deformed_vertices`` an (n, d) array (a list of them, one an object,
    with several objects), ``history`` one record an iteration, ``shape_id`` the stored
    deformed shape(s) with ``store_result``. ``r["J"]`` reads the job's result as sent."""

    J: float
    data_term: float
    regularity: float
    control_points: np.ndarray
    momenta: np.ndarray
    deformed_vertices: np.ndarray | list[np.ndarray]
    history: list[dict]
    iterations: int
    converged: bool
    job_id: str
    raw: dict
    data_terms: list[float] | None = None
    shape_id: str | list[str] | None = None

    def __getitem__(self, key: str) -> Any:
        return getattr(self, key) if key in _REGISTRATION_FIELDS else self.raw[key]


_REGISTRATION_FIELDS = {f.name for f in dataclasses.fields(Registration)}


def _is_arrays(shape: Any) -> bool:
    """Whether ``shape`` is one shape given as ``(vertices, cells)`` arrays (a point set:
    ``(points, weights)``, or a points array alone)."""
    return (
        (isinstance(shape, tuple) and len(shape) == 2 and all(isinstance(a, np.ndarray) for a in shape))
        or (hasattr(shape, "vertices") and hasattr(shape, "faces"))
        or (isinstance(shape, np.ndarray) and shape.ndim == 2)
    )


def _several(shapes: Any) -> bool:
    """Whether ``shapes`` is a list of objects (several objects of one subject)."""
    return isinstance(shapes, (list, tuple)) and not _is_arrays(shapes)


def _array(a) -> np.ndarray | None:
    return None if a is None else np.asarray(a, dtype=np.float64)


class Client:
    """A session with one service at ``base_url`` (default: ``$CURRENTS_URL``, else
    http://127.0.0.1:8000). ``api_key`` (default: ``$CURRENTS_API_KEY``) is sent as
    ``Authorization: Bearer <key>``."""

    def __init__(self, base_url: str | None = None, api_key: str | None = None, timeout: float = 300.0):
        base_url = base_url or os.environ.get("CURRENTS_URL") or "http://127.0.0.1:8000"
        key = api_key if api_key is not None else os.environ.get("CURRENTS_API_KEY")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"type": f"/problems/http-{r.status_code}", "detail": r.text[:500]}
            code = str(problem.get("type", "")).rsplit("/", 1)[-1] or f"http-{r.status_code}"
            raise ServiceError(r.status_code, code, str(problem.get("detail", "")), problem)
        return r

    # ------------------------------------------------------------ shapes

    def ref(self, shape: Any) -> str:
        """The id of ``shape``, given as an id, a record (what ``upload`` and ``shapes``
        return), a file path (a ``Path``, or a string naming an existing file), a
        ``trimesh.Trimesh``, ``(vertices, cells)`` arrays or a point set's arrays: files, meshes and arrays are
        uploaded first (the store keeps one copy of the same content)."""
        if isinstance(shape, dict):
            return str(shape["id"])
        if isinstance(shape, Path) or (isinstance(shape, str) and os.path.isfile(shape)) or _is_arrays(shape):
            return str(self.upload(shape)["id"])
        if isinstance(shape, str):
            return shape
        raise TypeError(f"a shape is an id, a record, a path, a trimesh mesh or (vertices, cells); not {type(shape)}")

    def upload(self, shape, name: str | None = None) -> dict:
        """Upload a file path, a ``trimesh.Trimesh``, ``(vertices, faces | edges)`` arrays
        (edges when the second array has 2 columns), or a point set: ``(points, weights)``
        (the second array one-dimensional) or a points array alone; the shape record."""
        if isinstance(shape, (str, Path)):
            path = Path(shape)
            data = {"name": name} if name else {}
            r = self.http.post("/shapes", files={"file": (path.name, path.read_bytes())}, data=data)
        elif hasattr(shape, "vertices") and hasattr(shape, "faces"):  # a trimesh.Trimesh
            body: dict[str, Any] = {
                "vertices": np.asarray(shape.vertices).tolist(),
                "faces": np.asarray(shape.faces).tolist(),
            }
            r = self.http.post("/shapes", json={**body, **({"name": name} if name else {})})
        else:
            vertices, cells = (shape, None) if isinstance(shape, np.ndarray) else shape
            cells = None if cells is None else np.asarray(cells)
            if cells is None or cells.ndim == 1:  # a point set, with its weights or 1 each
                body = {"points": np.asarray(vertices, dtype=float).tolist()}
                if cells is not None:
                    body["weights"] = cells.astype(float).tolist()
            else:
                key = "edges" if cells.ndim == 2 and cells.shape[1] == 2 else "faces"
                body = {"vertices": np.asarray(vertices, dtype=float).tolist(), key: cells.tolist()}
            r = self.http.post("/shapes", json={**body, **({"name": name} if name else {})})
        return self._check(r).json()

    def shapes(self) -> list[dict]:
        """Every stored shape's record (all pages)."""
        out, cursor = [], None
        while True:
            params = {"limit": 1000, **({"cursor": cursor} if cursor else {})}
            page = self._check(self.http.get("/shapes", params=params)).json()
            out += page["shapes"]
            cursor = page["next_cursor"]
            if cursor is None:
                return out

    def lengthscales(self, shapes: list[Any] | None = None) -> dict:
        """Suggested lengthscales (GET /lengthscales) for ``shapes`` (default: every shape
        the key sees): {"lengthscale", "deformation_lengthscale", "median_diameter", "shapes"}."""
        params = {"shapes": [self.ref(s) for s in shapes]} if shapes else None
        result: dict = self._check(self.http.get("/lengthscales", params=params)).json()
        return result

    def geometry(self, shape_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (n, d), faces or edges (m, k)) of a stored shape, in upload order; a
        point set's (points (n, d), weights (n,))."""
        body = self._check(self.http.get(f"/shapes/{shape_id}/geometry")).json()
        if "points" in body:
            return np.asarray(body["points"], float), np.asarray(body["weights"], float)
        return np.asarray(body["vertices"], float), np.asarray(body.get("faces") or body.get("edges"), np.int64)

    def delete(self, shape_id: str) -> None:
        self._check(self.http.delete(f"/shapes/{shape_id}"))

    # ------------------------------------------------------------ distances and matrices

    def distance(self, source: Any, target: Any, metric: dict, gradient: str = "source") -> Distance:
        """d^2 between two shapes (ids, records, paths or arrays: ``ref``), with its gradients
        as arrays."""
        body = {"source": self.ref(source), "target": self.ref(target), "metric": metric, "gradient": gradient}
        raw = self._check(self.http.post("/distances", json=body)).json()
        return Distance(
            raw["squared_distance"],
            raw["distance"],
            raw["error_bound"],
            raw["precision_used"],
            _array(raw["source_gradient"]),
            _array(raw["target_gradient"]),
            raw["metric"],
            raw,
            raw.get("source_gradient_error_bound"),
            raw.get("target_gradient_error_bound"),
        )

    def nearest(self, shape: Any, metric: dict, k: int = 10, among: list[Any] | None = None) -> dict:
        """The ``k`` stored shapes nearest to ``shape`` (POST /queries): {"shape", "metric",
        "method", "results": [{"id", "name", "squared_distance", "error_bound",
        "error_estimate"}, ...]} ascending; ``among`` ids (default: every shape seen)."""
        pool = "all" if among is None else [self.ref(s) for s in among]
        body = {"shape": self.ref(shape), "metric": metric, "k": k, "among": pool}
        result: dict = self._check(self.http.post("/queries", json=body)).json()
        return result

    def heatmap(self, job_id: str, path: str | Path | None = None) -> bytes:
        """A matrix job's heatmap (rows clustered), as PNG bytes (also written to ``path``)."""
        data = self._check(self.http.get(f"/jobs/{job_id}/heatmap.png")).content
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def embedding(
        self, job_id: str, path: str | Path | None = None, groups: list[str] | None = None
    ) -> tuple[np.ndarray, float, list[str]]:
        """A square matrix job's classical MDS embedding: (coordinates (n, 2), stress,
        labels); its picture written to ``path`` when given (points coloured by ``groups``,
        one a row)."""
        body = self._check(self.http.get(f"/jobs/{job_id}/embedding")).json()
        if path is not None:
            params = {"groups": groups} if groups else None
            png = self._check(self.http.get(f"/jobs/{job_id}/embedding.png", params=params)).content
            Path(path).write_bytes(png)
        return np.asarray(body["coordinates"]), body["stress"], body["labels"]

    def overlay(self, job_id: str, path: str | Path | None = None) -> bytes:
        """A registration job's overlay (source grey, target orange, deformed blue), as PNG
        bytes (also written to ``path``)."""
        data = self._check(self.http.get(f"/jobs/{job_id}/overlay.png")).content
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def atlas_picture(self, job_id: str, path: str | Path | None = None, groups: list[str] | None = None) -> bytes:
        """An atlas job's picture (explained variance, scores coloured by ``groups``, one a
        subject, the template over the deformed, mode 1), as PNG bytes (also written to
        ``path``)."""
        params = {"groups": groups} if groups else None
        data = self._check(self.http.get(f"/jobs/{job_id}/atlas.png", params=params)).content
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def _follow(self, job_id: str, unit: str, progress: bool, poll: float) -> dict:
        """Poll a job until it ends, with a tqdm bar (notebook-aware); its last status, or
        ServiceError when it did not succeed. Interrupted (Ctrl-C), it cancels the job."""
        bar = None
        try:
            while True:
                # the service answers when the job ends, or after ``poll`` s with its progress
                asked = time.monotonic()
                job = self._check(self.http.get(f"/jobs/{job_id}", params={"wait": min(poll, 60.0)})).json()
                if progress:
                    # a matrix counts pairs, a registration or an atlas iterations
                    done, total = (
                        ("iteration", "max_iterations")
                        if "iteration" in job["progress"]
                        else ("done_pairs", "total_pairs")
                    )
                    if bar is None:
                        from tqdm.auto import tqdm

                        bar = tqdm(total=job["progress"][total], unit=unit, desc=job["kind"])
                    bar.update(job["progress"][done] - bar.n)
                    if job.get("registration"):
                        bar.set_postfix(J=f"{job['registration']['J']:.4g}", refresh=False)
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(max(0.0, poll - (time.monotonic() - asked)))  # a service that does not wait
        except KeyboardInterrupt:  # the caller gave up on it: so does the service, if it can be reached
            with contextlib.suppress(ServiceError, httpx.HTTPError):
                self.cancel(job_id)
            raise
        finally:
            if bar is not None:
                bar.close()
        if job["status"] != "succeeded":
            raise ServiceError(409, f"job-{job['status']}", job.get("error") or f"job {job_id} {job['status']}", job)
        return job

    # ------------------------------------------------------------ jobs

    def jobs(self, status: str | None = None) -> list[dict]:
        """Every job the key sees (GET /jobs, all pages), newest first; only those of
        ``status`` (queued, running, succeeded, failed, cancelled) when given."""
        out: list[dict] = []
        params: dict[str, Any] = {"limit": 1000, **({"status": status} if status else {})}
        while True:
            page = self._check(self.http.get("/jobs", params=params)).json()
            out.extend(page["jobs"])
            if page["next_cursor"] is None:
                return out
            params["cursor"] = page["next_cursor"]

    def job(self, job_id: str) -> dict:
        """A job's status (GET /jobs/{id})."""
        result: dict = self._check(self.http.get(f"/jobs/{job_id}")).json()
        return result

    def cancel(self, job_id: str) -> dict:
        """Cancel a queued or running job; its status (an ended job is left as it is)."""
        result: dict = self._check(self.http.delete(f"/jobs/{job_id}", params={"cancel_only": "true"})).json()
        return result

    def resume(self, job_id: str) -> dict:
        """Queue a failed or cancelled job again, from its finished tiles or checkpoint."""
        result: dict = self._check(self.http.post(f"/jobs/{job_id}/resume")).json()
        return result

    def delete_job(self, job_id: str, timeout: float = 60.0) -> None:
        """Delete a job with its result; a queued or running one is cancelled first (and
        deleted once it has stopped, within ``timeout`` seconds)."""
        deadline = time.monotonic() + timeout
        while self._check(self.http.delete(f"/jobs/{job_id}")).status_code != 204:
            if time.monotonic() > deadline:
                raise ServiceError(409, "job-busy", f"job {job_id} did not stop within {timeout:g} s", {})
            time.sleep(0.05)

    def register(
        self,
        source: Any,
        target: Any,
        metric: dict | list[dict],
        deformation: dict,
        noise_std: float | list[float] = 1.0,
        max_iterations: int = 100,
        tolerance: float = 1e-4,
        store_result: bool = False,
        progress: bool = True,
        poll: float = 0.2,
    ) -> Registration:
        """Register a shape onto another (ids, records, paths or arrays: ``ref``) as a job,
        following its iterations; the job's result as a ``Registration``. Several objects:
        ``source`` and ``target`` lists, ``metric`` and ``noise_std`` one for all or one an
        object; ``deformed_vertices`` is then a list of arrays, one an object, as are
        ``shape_id`` and ``data_terms``."""
        several = _several(source)
        body = {
            "source": [self.ref(s) for s in source] if several else self.ref(source),
            "target": [self.ref(t) for t in target] if _several(target) else self.ref(target),
            "metric": metric,
            "deformation": deformation,
            "noise_std": noise_std,
            "max_iterations": max_iterations,
            "tolerance": tolerance,
            "store_result": store_result,
        }
        job_id = self._check(self.http.post("/registrations", json=body)).json()["job_id"]
        self._follow(job_id, "iteration", progress, poll)
        raw = self._check(self.http.get(f"/jobs/{job_id}/result")).json()
        moved = raw["deformed_vertices"]
        return Registration(
            raw["J"],
            raw["data_term"],
            raw["regularity"],
            np.asarray(raw["control_points"], float),
            np.asarray(raw["momenta"], float),
            [np.asarray(v, float) for v in moved] if several else np.asarray(moved, float),
            raw["history"],
            raw["iterations"],
            raw["converged"],
            job_id,
            raw,
            raw.get("data_terms"),
            raw.get("shape_id"),
        )

    def atlas(
        self,
        subjects: list[Any],
        metric: dict | list[dict],
        deformation: dict,
        template: Any = "medoid",
        noise_std: float | list[float] = 1.0,
        max_iterations: int = 100,
        tolerance: float = 1e-4,
        progress: bool = True,
        poll: float = 0.2,
        **options: Any,
    ) -> dict:
        """The deterministic atlas of ``subjects`` (ids or records; a subject of several
        objects: a list of them) from ``template`` (an id or record, a list an object, or
        "medoid") as a job, following its iterations; the job's result with
        ``template_vertices`` as arrays (a list of arrays with several objects) and
        ``momenta`` as a (subjects, n, d) array. ``options``: the other fields of
        POST /atlases (freeze_template, freeze_control_points, template_gradient,
        sobolev_lengthscale, orient_template, store_result)."""
        several = _several(subjects[0])
        body = {
            "subjects": [[self.ref(o) for o in s] for s in subjects] if several else [self.ref(s) for s in subjects],
            "template": template
            if isinstance(template, str) and template == "medoid"
            else [self.ref(t) for t in template]
            if _several(template)
            else self.ref(template),
            "metric": metric,
            "deformation": deformation,
            "noise_std": noise_std,
            "max_iterations": max_iterations,
            "tolerance": tolerance,
            **options,
        }
        job_id = self._check(self.http.post("/atlases", json=body)).json()["job_id"]
        self._follow(job_id, "iteration", progress, poll)
        result = self._check(self.http.get(f"/jobs/{job_id}/result")).json()
        t = result["template_vertices"]
        result["template_vertices"] = [np.asarray(v, float) for v in t] if several else np.asarray(t, float)
        result["momenta"] = np.asarray(result["momenta"], float)
        result["job_id"] = job_id
        return result

    def modes(self, job_id: str) -> dict:
        """An atlas job's statistics (``/jobs/{id}/modes``): explained_variance, scores (a
        (subjects, modes) array), sd and each mode's momenta and meshes."""
        out = self._check(self.http.get(f"/jobs/{job_id}/modes")).json()
        out["scores"] = np.asarray(out["scores"], float)
        return out

    def summary(self, job_id: str, nearest: int = 3) -> dict:
        """A square matrix job's medoid, kernel PCA and nearest shapes (``/jobs/{id}/summary``)."""
        out = self._check(self.http.get(f"/jobs/{job_id}/summary", params={"nearest": nearest})).json()
        out["scores"] = np.asarray(out["scores"], float)
        return out

    def matrix(
        self,
        shapes: list[Any],
        metric: dict,
        columns: list[Any] | None = None,
        progress: bool = True,
        poll: float = 0.2,
    ) -> Matrix:
        """Submit a matrix job over ``shapes`` (ids, records, paths or arrays: ``ref``),
        follow its progress (a tqdm bar, notebook-aware) and return its labelled result."""
        body: dict[str, Any] = {"shapes": [self.ref(s) for s in shapes], "metric": metric}
        if columns is not None:
            body["columns"] = [self.ref(s) for s in columns]
        job_id = self._check(self.http.post("/matrices", json=body)).json()["job_id"]
        job = self._follow(job_id, "pair", progress, poll)
        npz = np.load(
            io.BytesIO(self._check(self.http.get(f"/jobs/{job_id}/result", params={"format": "npz"})).content)
        )
        rows, columns, row_labels, column_labels = (
            npz[k].tolist() for k in ("rows", "columns", "row_labels", "column_labels")
        )
        spectral = "error_estimates" in npz.files  # a spectral matrix's result carries them
        return Matrix(
            npz["squared_distances"],
            npz["error_bounds"],
            rows,
            columns,
            row_labels,
            column_labels,
            job["metric"],
            method="spectral" if spectral else "exact",
            error_estimates=npz["error_estimates"] if spectral else None,
            job_id=job_id,
        )
