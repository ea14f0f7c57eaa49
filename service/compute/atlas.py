"""The deterministic atlas: one template and one deformation a subject, estimated together.

    J(T, q, p_1..p_N) = sum_i [ sum_k D_k(phi_i(T_k), S_ik) / sigma_k^2 + p_i' K(q, q) p_i ]

T the template's objects (their vertices), q the control points every subject shares, p_i
subject i's momenta and phi_i the flow they shoot (``lddmm``): Deformetrica 4.3's
objective. All N registrations are evaluated in one batch on the device
(``BatchObjective``); the template's gradient is the sum of the subjects' pull-backs to
t = 0, the control points' the sum of theirs. L-BFGS-B minimises J over every subject's
momenta, the template (unless frozen) and the control points (unless frozen).

The template moves as T = T0 + S a / N with a the optimiser's variables and S either the
identity ("plain") or ("sobolev") the Gaussian Gram matrix of the template's vertices of
lengthscale l_s / sqrt(2), l_s the Sobolev kernel's (by default the deformation's): the
gradient with respect to a is S g / N, and a step along it moves the template by S S g / N^2,
S S being close to a multiple of the Sobolev kernel K_s (a Gaussian convolved with itself is
one sqrt(2) wider): Deformetrica's Sobolev-smoothed step, but as the exact gradient of a
change of variables, so that L-BFGS's line search and curvature pairs stay consistent.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..domain.deformation import ATLAS_MOMENTA_VARIABLES, Deformation, check_length, check_noise_std, per_object
from ..domain.errors import InvalidRequest, OutOfRange
from ..domain.metrics import MetricSpec
from ..domain.shapes import Shape
from . import engine, lddmm, statistics
from .device import Device
from .registration import BatchObjective, Cancelled, Metrics, Objective, as_uploaded, kernel_powers, lbfgs, step
from .shooting import DeviceShooting

TEMPLATE_GRADIENTS = ("sobolev", "plain")
MODE_STEPS = (-2.0, -1.0, 1.0, 2.0)  # standard deviations a mode's meshes are shot to
MODE_MESHES = 5  # modes given as meshes (every mode's variance and scores are given)
SMOOTHING_ROWS = 512  # rows of K_s formed at once


def flipped(shape: Shape) -> Shape:
    """``shape`` with every face's (edge's) vertex order reversed: normals (tangents) the
    other way, the same vertices."""
    return Shape(
        shape.vertices,
        np.ascontiguousarray(shape.elements[:, ::-1]),
        shape.kind,
        shape.input_dim,
        0,
        shape.name,
        shape.weights,
    )


def oriented(metric: MetricSpec) -> bool:
    """Whether a metric tells a shape from its flipped copy (currents, the oriented varifold)."""
    return metric.metric == "currents" or (metric.metric == "varifold" and metric.orientation == "oriented")


def smoothing(points: np.ndarray, lengthscale: float) -> Callable[[np.ndarray], np.ndarray]:
    """a (m, d) -> K_s a (m, d), K_s the Gaussian Gram matrix of ``points`` (m, d), formed
    SMOOTHING_ROWS rows at a time."""
    c = 1.0 / lengthscale**2

    def apply(a: np.ndarray) -> np.ndarray:
        out = np.empty_like(a)
        for start in range(0, len(points), SMOOTHING_ROWS):
            rows = slice(start, start + SMOOTHING_ROWS)
            out[rows] = lddmm.gaussian(points[rows], points, c) @ a
        return out

    return apply


@dataclasses.dataclass
class AtlasCheckpoint:
    """Where an atlas stands after an iteration: the history so far, the template's vertices
    (all objects' rows, the deformation's dimension), the control points (n, d) and the
    momenta (N, n, d)."""

    history: list[dict[str, Any]]
    template: np.ndarray
    control_points: np.ndarray
    momenta: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "history": self.history,
            "template": self.template.tolist(),
            "control_points": self.control_points.tolist(),
            "momenta": self.momenta.tolist(),
        }

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> AtlasCheckpoint:
        return cls(
            [dict(h) for h in obj["history"]],
            np.asarray(obj["template"], float),
            np.asarray(obj["control_points"], float),
            np.asarray(obj["momenta"], float),
        )


@dataclasses.dataclass
class Atlas:
    """The answer. ``template`` one (m_k, input_dim) array an object; ``momenta`` (N, n, d);
    ``subject_data_terms`` (N, K) each D_ik unweighted; ``deformed`` the template flowed
    onto each subject, (N, K) arrays; ``orientation`` one record an object; ``modes`` the
    momenta's principal modes, ``mode_meshes[m][s][k]`` object k of mode m shot to
    MODE_STEPS[s] standard deviations."""

    J: float
    data_term: float
    weighted_data_term: float
    regularity: float
    template: list[np.ndarray]
    control_points: np.ndarray
    momenta: np.ndarray
    subject_data_terms: list[list[float]]
    subject_regularity: list[float]
    deformed: list[list[np.ndarray]]
    history: list[dict[str, Any]]
    iterations: int
    evaluations: int
    converged: bool
    message: str
    elapsed_s: float
    orientation: list[dict[str, Any]]
    modes: statistics.MomentaModes
    mode_meshes: list[list[list[np.ndarray]]]
    elements: list[np.ndarray] = dataclasses.field(default_factory=list)  # each template object's faces or edges

    def statistics(self) -> dict[str, Any]:
        """The modes as ``/jobs/{id}/modes`` gives them."""
        comp = self.modes.components
        return {
            "explained_variance": comp.explained_variance.tolist(),
            "eigenvalues": comp.eigenvalues.tolist(),
            "sd": self.modes.sd.tolist(),
            "scores": comp.scores.tolist(),
            "steps": list(MODE_STEPS),
            "modes": [
                {
                    "mode": m,
                    "explained_variance": float(comp.explained_variance[m]),
                    "sd": float(self.modes.sd[m]),
                    "direction": self.modes.directions[m].tolist(),
                    "meshes": [
                        {"sd": t, "vertices": [v.tolist() for v in meshes]} for t, meshes in zip(MODE_STEPS, steps)
                    ],
                }
                for m, steps in enumerate(self.mode_meshes)
            ],
        }

    def to_dict(self, several: bool) -> dict[str, Any]:
        """The job's answer; ``several``: a list an object (else the one object's)."""

        def one_or_all(values: list[Any]) -> Any:
            return values if several else values[0]

        return {
            "J": self.J,
            "data_term": self.data_term,
            "weighted_data_term": self.weighted_data_term,
            "regularity": self.regularity,
            "template_vertices": one_or_all([t.tolist() for t in self.template]),
            "template_elements": one_or_all([e.tolist() for e in self.elements]),
            "control_points": self.control_points.tolist(),
            "momenta": self.momenta.tolist(),
            "subjects": [
                {
                    "data_term": float(sum(ds)),
                    **({"data_terms": ds} if several else {}),
                    "regularity": r,
                    "deformed_vertices": one_or_all([v.tolist() for v in deformed]),
                }
                for ds, r, deformed in zip(self.subject_data_terms, self.subject_regularity, self.deformed)
            ],
            "orientation": self.orientation,
            "history": self.history,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "converged": self.converged,
            "message": self.message,
            "elapsed_s": self.elapsed_s,
            "statistics": self.statistics(),
        }


def orientation_report(
    template: Sequence[Shape],
    subjects: Sequence[Sequence[Shape]],
    metrics: Sequence[MetricSpec],
    device: Device | None,
) -> list[dict[str, Any]]:
    """For each template object: whether its orientation is that of its subjects. Under an
    oriented metric, subject i is "against" the template where the flipped template is nearer
    to it than the template is; the template is "against" where most subjects are. Under an
    unoriented metric orientation does not matter ("not-compared")."""
    out = []
    for k, (shape, spec) in enumerate(zip(template, metrics)):
        if not oriented(spec):
            out.append({"object": k, "orientation": "not-compared", "subjects_against": 0})
            continue
        other = flipped(shape)
        against = 0
        for subject in subjects:
            same = engine.squared_distance(shape, subject[k], spec, gradient="none", device=device).squared_distance
            flip = engine.squared_distance(other, subject[k], spec, gradient="none", device=device).squared_distance
            against += int(flip < same)
        verdict = "against" if 2 * against > len(subjects) else "with"
        out.append({"object": k, "orientation": verdict, "subjects_against": against})
    return out


def medoid_subject(
    subjects: Sequence[Sequence[Shape]],
    metrics: Sequence[MetricSpec],
    noise: Sequence[float],
    device: Device,
) -> int:
    """The subject whose objects have the least sum over the others of sum_k D_k / sigma_k^2
    (``statistics.medoid`` of the weighted matrix)."""
    from .matrix import compute_matrix

    total = np.zeros((len(subjects), len(subjects)))
    for k, (spec, sigma) in enumerate(zip(metrics, noise)):
        exact = MetricSpec.parse(spec, method="exact")
        d2 = np.asarray(compute_matrix([s[k] for s in subjects], None, exact, device))
        total += d2 / float(sigma) ** 2
    return statistics.medoid(total)


@dataclasses.dataclass
class SubjectTerms:
    """What the subjects' registrations give at (p, x, q): each subject's J_i, D_i (its
    objects' D_ik summed), R_i, D_ik and final vertices (m, d); with the gradients, each
    dJ_i/dp_i (N, n, d) and the sums over the subjects of dJ_i/dq (n, d) and dJ_i/dx (m, d)."""

    J: list[float]
    D: list[float]
    R: list[float]
    Ds: list[list[float]]
    finals: list[np.ndarray]
    gp: np.ndarray | None = None
    gq: np.ndarray | None = None
    gx: np.ndarray | None = None


def merge(parts: Sequence[SubjectTerms]) -> SubjectTerms:
    """Groups of subjects' terms, in order, as one (gradients summed group by group)."""
    out = SubjectTerms([], [], [], [], [])
    for part in parts:
        out.J += part.J
        out.D += part.D
        out.R += part.R
        out.Ds += part.Ds
        out.finals += part.finals
    if all(part.gp is not None for part in parts):
        out.gp = np.concatenate([part.gp for part in parts if part.gp is not None])
        out.gq = np.sum([part.gq for part in parts if part.gq is not None], axis=0)
        out.gx = np.sum([part.gx for part in parts if part.gx is not None], axis=0)
    return out


Subjects = Callable[[np.ndarray, np.ndarray, np.ndarray, bool], SubjectTerms | None]


class BatchSubjects:
    """The subjects' registrations from one template in one ``BatchObjective`` on ``device``:
    called with (momenta (N, n, d), template (m, d), control points (n, d), with_grad), their
    ``SubjectTerms``, or None where a J or a gradient is not finite."""

    def __init__(
        self,
        objects: Sequence[Shape],
        cohort: Sequence[Sequence[Shape]],
        specs: Sequence[Metrics],
        noise: Sequence[float],
        deformation: Deformation,
        device: Device,
        check: Callable[[], None] | None = None,
    ):
        self.batch = BatchObjective(
            [(objects, subject, specs, noise) for subject in cohort], deformation, device, check
        )

    def __call__(self, p: np.ndarray, x: np.ndarray, q: np.ndarray, with_grad: bool) -> SubjectTerms | None:
        batch, N = self.batch, len(p)
        evals = batch.value_and_grad([q] * N, list(p), with_grad, [x] * N)
        if not all(math.isfinite(e[0]) for e in evals):
            return None
        out = SubjectTerms(
            [e[0] for e in evals],
            [e[1] for e in evals],
            [e[2] for e in evals],
            [list(o.last_data_terms) for o in batch.objectives],
            [e[5] for e in evals],
        )
        if with_grad:
            gps = [e[4] for e in evals if e[4] is not None]
            gqs = [e[3] for e in evals if e[3] is not None]
            gxs = [g for g in batch.vertex_gradients if g is not None]
            if not len(gps) == len(gqs) == len(gxs) == N:
                return None
            out.gp, out.gq, out.gx = np.stack(gps), np.sum(gqs, axis=0), np.sum(gxs, axis=0)
        return out


# (objects, cohort, specs, noise, deformation) -> the subjects' evaluator somewhere else (Dask)
Spread = Callable[
    [Sequence[Shape], Sequence[Sequence[Shape]], Sequence[MetricSpec], Sequence[float], Deformation], Subjects
]


class AtlasObjective:
    """J and its gradient over the optimiser's variables z = (the momenta (N, n, d), the
    template's a (m, d) unless frozen, the control points (n, d) unless frozen), every
    subject's registration in one ``BatchSubjects`` on ``device`` (or where ``spread``
    sends them); x_base, q_start, p_start the start (``resume``'s, else the template, its
    grid and zero momenta)."""

    def __init__(
        self,
        objects: Sequence[Shape],
        cohort: Sequence[Sequence[Shape]],
        specs: Sequence[MetricSpec],
        noise: Sequence[float],
        deformation: Deformation,
        device: Device,
        check: Callable[[], None] | None = None,
        freeze_template: bool = False,
        template_gradient: str = "sobolev",
        sobolev_lengthscale: float | None = None,
        resume: AtlasCheckpoint | None = None,
        spread: Spread | None = None,
        template_scale: float | None = None,
    ):
        """``template_scale``: of the template's variables, 1 / N by default (bench/atlas.py
        compares others)."""
        if spread is None:
            self.subjects: Subjects = BatchSubjects(objects, cohort, specs, noise, deformation, device, check)
        else:
            self.subjects = spread(objects, cohort, specs, noise, deformation)
        # subject 0's registration: the template's rows, dimension and control points
        first = self.first = Objective(objects, cohort[0], specs, deformation, noise, None, own_shooting=False)
        self.evaluations = 0
        N, dim = self.N, self.dim = len(cohort), first.dim
        self.x_base = (
            first.vertices if resume is None else np.asarray(resume.template, float).reshape(first.vertices.shape)
        )
        self.q_start = first.q0 if resume is None else np.asarray(resume.control_points, float).reshape(first.q0.shape)
        n = self.n = len(self.q_start)
        self.p_start = np.zeros((N, n, dim)) if resume is None else np.asarray(resume.momenta, float).reshape(N, n, dim)
        self.free_q, self.free_x = not deformation.freeze_control_points, not freeze_template
        # the template's gradient sums N subjects' pull-backs (and its curvature N subjects'
        # too): its variables scaled by 1 / N keep L-BFGS's one step size fit for them and
        # for each subject's momenta alike (docs/atlas.md)
        scale = 1.0 / N if template_scale is None else float(template_scale)
        # S of lengthscale l_s / sqrt(2): S S ~ K_s, Deformetrica's smoothing; S = K_s itself
        # would smooth the steps by K_s^2, a kernel sqrt(2) wider, and L-BFGS would take far
        # more iterations (docs/atlas.md)
        kernel = smoothing(self.x_base, (sobolev_lengthscale or deformation.lengthscale) / math.sqrt(2))
        self.smooth: Callable[[np.ndarray], np.ndarray] = (
            (lambda a: scale * kernel(a)) if template_gradient == "sobolev" else (lambda a: scale * a)
        )
        m = self.m = len(self.x_base)
        self.sizes = [N * n * dim, m * dim if self.free_x else 0, n * dim if self.free_q else 0]
        self.ends = np.cumsum([0] + self.sizes)
        # p_i = K^a z_i, K at the starting control points (registration.register's variables)
        self.to_p, self.from_p = kernel_powers(self.q_start, first.c, deformation.momenta_power)

    def start(self) -> np.ndarray:
        """z at the start."""
        q = self.q_start.ravel() if self.free_q else np.zeros(0)
        z = self.p_start if self.from_p is None else np.einsum("ab,ibd->iad", self.from_p, self.p_start)
        return np.concatenate([z.ravel(), np.zeros(self.sizes[1]), q])

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(momenta (N, n, d), template (m, d), control points (n, d)) of z."""
        e = self.ends
        p = z[: e[1]].reshape(self.N, self.n, self.dim)
        if self.to_p is not None:
            p = np.einsum("ab,ibd->iad", self.to_p, p)
        x = self.x_base + self.smooth(z[e[1] : e[2]].reshape(self.m, self.dim)) if self.free_x else self.x_base
        q = z[e[2] :].reshape(self.n, self.dim) if self.free_q else self.q_start
        return p, x, q

    def evaluate(self, p: np.ndarray, x: np.ndarray, q: np.ndarray, with_grad: bool) -> dict[str, Any] | None:
        """J and its parts (and gradients gp (N, n, d), gx (m, d), gq (n, d)) at (p, x, q);
        None where J or a gradient is not finite."""
        terms = self.subjects(p, x, q, with_grad)
        self.evaluations += 1
        if terms is None:
            return None
        out: dict[str, Any] = {
            "J": math.fsum(terms.J),
            "D": math.fsum(terms.D),
            "R": math.fsum(terms.R),
            "Ds": terms.Ds,
            "Rs": terms.R,
            "finals": terms.finals,
            "p": p,
            "x": x,
            "q": q,
        }
        if with_grad:
            if terms.gp is None or terms.gq is None or terms.gx is None:
                return None
            out["gp"], out["gq"], out["gx"] = terms.gp, terms.gq, terms.gx
            if not all(np.all(np.isfinite(out[g])) for g in ("gp", "gq", "gx")):
                return None
        return out

    def fun(self, z: np.ndarray) -> tuple[float, np.ndarray, dict[str, Any] | None]:
        """(J, dJ/dz, the evaluation) at z; (+inf, zeros, None) where J is not finite (a
        line search's trial step too long)."""
        p, x, q = self.unpack(z)
        try:
            ev = self.evaluate(p, x, q, True)
        except OutOfRange:
            ev = None
        if ev is None:
            return math.inf, np.zeros_like(z), None
        ev["z"] = z.copy()
        gp = ev["gp"] if self.to_p is None else np.einsum("ab,ibd->iad", self.to_p, ev["gp"])  # K^a symmetric
        parts = [gp.ravel()]
        if self.free_x:
            parts.append(self.smooth(ev["gx"]).ravel())
        if self.free_q:
            parts.append(ev["gq"].ravel())
        return ev["J"], np.concatenate(parts), ev


def build_atlas(
    template: Shape | Sequence[Shape],
    subjects: Sequence[Shape | Sequence[Shape]],
    metric: Metrics | Sequence[Metrics],
    deformation: Deformation | dict[str, Any],
    noise_std: float | Sequence[float] = 1.0,
    device: Device | None = None,
    max_iterations: int = 100,
    tolerance: float = 1e-4,
    freeze_template: bool = False,
    template_gradient: str = "sobolev",
    sobolev_lengthscale: float | None = None,
    orient_template: bool = False,
    progress: Callable[[dict[str, Any]], bool | None] | None = None,
    stop: Callable[[], bool] | None = None,
    resume: AtlasCheckpoint | None = None,
    checkpoint: Callable[[AtlasCheckpoint], None] | None = None,
    spread: Spread | None = None,
    template_scale: float | None = None,
) -> Atlas:
    """Estimate the atlas of ``subjects`` (each a shape, or a list of one shape an object of
    ``template``) from ``template``: minimise J with L-BFGS-B from zero momenta (or from
    ``resume``), for at most ``max_iterations`` or until J decreases by less than
    ``tolerance`` relatively. ``metric`` and ``noise_std``: one for all objects or one an
    object. ``orient_template``: flip the template objects the orientation report finds
    against their subjects before starting. ``progress``, ``stop``, ``checkpoint`` as for
    ``registration.register``; ``spread`` evaluates the subjects elsewhere (a Dask cluster:
    ``jobs.cluster.DaskSubjects``) instead of in one batch on ``device``."""
    t0 = time.perf_counter() - (resume.history[-1]["elapsed_s"] if resume is not None else 0.0)
    if device is None:
        raise InvalidRequest("an atlas runs on a device: none is open", code="bad-atlas")
    if not isinstance(deformation, Deformation):
        deformation = Deformation.parse({"momenta_variables": ATLAS_MOMENTA_VARIABLES, **deformation})
    if sobolev_lengthscale is not None:
        check_length(sobolev_lengthscale, "sobolev_lengthscale", "bad-atlas")
    if template_gradient not in TEMPLATE_GRADIENTS:
        raise InvalidRequest(
            f"template_gradient {template_gradient!r}: one of {', '.join(TEMPLATE_GRADIENTS)}", code="bad-atlas"
        )
    objects = [template] if isinstance(template, Shape) else list(template)
    cohort = [[s] if isinstance(s, Shape) else list(s) for s in subjects]
    if len(cohort) < 1:
        raise InvalidRequest("an atlas of no subjects", code="bad-atlas")
    for i, subject in enumerate(cohort):
        if len(subject) != len(objects):
            raise InvalidRequest(
                f"subject {i} has {len(subject)} objects and the template {len(objects)}: one an object",
                code="bad-atlas",
            )
    K = len(objects)
    specs = [MetricSpec.parse(m) if not hasattr(m, "spec") else m.spec for m in per_object(metric, K, "metrics")]
    noise = [check_noise_std(s) for s in per_object(noise_std, K, "noise_std values")]
    orientation = orientation_report(objects, cohort, specs, device)
    if orient_template:
        objects = [flipped(s) if o["orientation"] == "against" else s for s, o in zip(objects, orientation)]
        for o in orientation:
            o["flipped"] = o["orientation"] == "against"

    def check() -> None:
        if stop is not None and stop():
            raise Cancelled

    problem = AtlasObjective(
        objects,
        cohort,
        specs,
        noise,
        deformation,
        device,
        check,
        freeze_template,
        template_gradient,
        sobolev_lengthscale,
        resume,
        spread,
        template_scale,
    )
    first, dim = problem.first, problem.dim
    last: dict[str, Any] = {}

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        J, g, ev = problem.fun(z)
        if ev is not None:
            last.update(ev)
        return J, g

    start = problem.evaluate(problem.p_start, problem.x_base, problem.q_start, False)
    if start is None:
        raise InvalidRequest(
            "J is not a number at the start (the template, or the momenta resumed, flow beyond float64's range, "
            "or a data term over noise_std^2 overflows): raise noise_std",
            code="bad-atlas",
        )
    if resume is None:
        history = [step(0, start["J"], start["D"], start["R"], t0)]
        if progress is not None and progress(history[-1]) is False:
            raise Cancelled
    else:
        history = [dict(h) for h in resume.history]
    best: dict[str, Any] = dict(start)

    def callback(zk: np.ndarray) -> None:
        if last.get("z") is None or not np.array_equal(last["z"], zk):
            fun(zk)  # the iterate L-BFGS kept is not the last point it tried
        best.update({k: last[k] for k in ("J", "D", "R", "Ds", "Rs", "finals", "p", "x", "q")})
        history.append(step(len(history), last["J"], last["D"], last["R"], t0))
        if checkpoint is not None:
            checkpoint(
                AtlasCheckpoint([dict(h) for h in history], last["x"].copy(), last["q"].copy(), last["p"].copy())
            )
        if progress is not None and progress(history[-1]) is False:
            raise Cancelled

    converged, message = lbfgs(fun, problem.start(), callback, int(max_iterations) - (len(history) - 1), tolerance)
    p, x, q = best["p"], best["x"], best["q"]
    ends_k = [term.rows for term in first.terms]
    uploaded = [as_uploaded(s, x[r], dim) for s, r in zip(objects, ends_k)]
    deformed = [[as_uploaded(s, f[r], dim) for s, r in zip(objects, ends_k)] for f in best["finals"]]
    modes = statistics.momenta_modes(q, p, 1.0 / deformation.lengthscale**2)
    meshes = mode_meshes(modes, q, x, objects, ends_k, dim, deformation, device, check)
    weighted = best["J"] - best["R"]
    return Atlas(
        J=float(best["J"]),
        data_term=float(best["D"]),
        weighted_data_term=float(weighted),
        regularity=float(best["R"]),
        template=uploaded,
        control_points=q.copy(),
        momenta=p.copy(),
        subject_data_terms=[[float(v) for v in ds] for ds in best["Ds"]],
        subject_regularity=[float(r) for r in best["Rs"]],
        deformed=deformed,
        history=history,
        iterations=len(history) - 1,
        evaluations=problem.evaluations,
        converged=converged,
        message=message,
        elapsed_s=time.perf_counter() - t0,
        orientation=orientation,
        modes=modes,
        mode_meshes=meshes,
        elements=[np.asarray(s.elements) for s in objects],
    )


def mode_meshes(
    modes: statistics.MomentaModes,
    q: np.ndarray,
    x: np.ndarray,
    objects: Sequence[Shape],
    rows: Sequence[slice],
    dim: int,
    deformation: Deformation,
    device: Device,
    check: Callable[[], None] | None = None,
) -> list[list[list[np.ndarray]]]:
    """The template x (m, dim) shot along t sd_m direction_m for the first MODE_MESHES modes
    and every t of MODE_STEPS, in one batch: [mode][step][object] (m_k, input_dim)."""
    count = min(MODE_MESHES, len(modes.sd))
    if count == 0:
        return []
    shots = [(m, t) for m in range(count) for t in MODE_STEPS]
    shooting = DeviceShooting(device, deformation.lengthscale, dim, deformation.time_points, len(q), len(x), len(shots))
    finals = shooting.shoot_batch(
        [q] * len(shots), [t * modes.sd[m] * modes.directions[m] for m, t in shots], [x] * len(shots), check
    )
    out: list[list[list[np.ndarray]]] = [[] for _ in range(count)]
    for (m, _), f in zip(shots, finals):
        out[m].append([as_uploaded(s, f[r], dim) for s, r in zip(objects, rows)])
    return out
