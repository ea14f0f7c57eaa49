"""Registration: the LDDMM deformation of a source shape that best matches a target.

    J(q0, p0) = D(phi(S), T) / sigma^2 + p0' K(q0, q0) p0

with phi the flow of the geodesic shot from (q0, p0) (``lddmm``), D the squared distance of
any metric of the service (its gradient from the kernels), sigma the noise standard
deviation. J and its exact gradient (``lddmm.pullback``) go to scipy's L-BFGS-B.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.optimize import minimize  # slow to import: this module is imported when a registration runs

from ..domain.deformation import Deformation, check_noise_std, per_object
from ..domain.errors import InvalidRequest, OutOfRange
from ..domain.metrics import BoundMetric, MetricSpec, SelfTerm, bind_objects
from ..domain.shapes import Shape
from . import engine, lddmm
from .device import Device
from .host_threads import one_blas_thread
from .shooting import DeviceShooting


@dataclasses.dataclass
class Registration:
    """The answer: J and its terms, the optimised (q0, p0), the flowed source vertices
    (n_vertices, input_dim) in upload order, the history per iteration."""

    J: float
    data_term: float
    regularity: float
    control_points: np.ndarray
    momenta: np.ndarray
    deformed_vertices: np.ndarray | list[np.ndarray]
    history: list[dict[str, Any]]
    iterations: int
    evaluations: int
    converged: bool
    message: str
    elapsed_s: float
    data_terms: list[float] | None = None  # several objects: each D_k (data_term is their sum)

    def to_dict(self) -> dict[str, Any]:
        several = isinstance(self.deformed_vertices, list)
        out = {
            "J": self.J,
            "data_term": self.data_term,
            "regularity": self.regularity,
            "control_points": self.control_points.tolist(),
            "momenta": self.momenta.tolist(),
            "deformed_vertices": [v.tolist() for v in self.deformed_vertices]
            if isinstance(self.deformed_vertices, list)
            else self.deformed_vertices.tolist(),
            "history": self.history,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "converged": self.converged,
            "message": self.message,
            "elapsed_s": self.elapsed_s,
        }
        if several:
            out["data_terms"] = self.data_terms
        return out


@dataclasses.dataclass
class Checkpoint:
    """Where a registration stands after an iteration: the history so far (iteration 0 the
    start) and the current control points and momenta (n, d), to resume from."""

    history: list[dict[str, Any]]
    control_points: np.ndarray
    momenta: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "history": self.history,
            "control_points": self.control_points.tolist(),
            "momenta": self.momenta.tolist(),
        }

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> Checkpoint:
        return cls(
            [dict(h) for h in obj["history"]],
            np.asarray(obj["control_points"], float),
            np.asarray(obj["momenta"], float),
        )


@dataclasses.dataclass
class DataTerm:
    """Object k of a registration: its source (in the deformation's dimension), its rows in
    the flowed vertices, its target, its metric bound to them and its weight 1 / sigma_k^2;
    the target's self-terms by precision, each computed once and reused; the precision the
    latest evaluation ended in, where the next begins (precision auto: a term that needed
    double is not tried in single again, a try whose answer it would not use)."""

    source: Shape
    rows: slice
    target: Shape
    metric: BoundMetric
    weight: float
    target_terms: dict[str, tuple[None, SelfTerm]] | None = None
    precision: str | None = None


Objects = Shape | Sequence[Shape]
# (J, D, regularity, dJ/dq0, dJ/dp0, final vertices): an evaluation (no gradients: None)
Evaluation = tuple[float, float, float, np.ndarray | None, np.ndarray | None, np.ndarray]
Metrics = BoundMetric | MetricSpec | dict[str, Any]


class Objective:
    """J(q0, p0) = sum_k D_k(phi(S_k), T_k) / sigma_k^2 + p0' K(q0, q0) p0 and its gradient
    for the objects (source_k, target_k), each with its metric and noise, all moved by one
    deformation (a single object: lists of one)."""

    def __init__(
        self,
        source: Objects,
        target: Objects,
        metric: Metrics | Sequence[Metrics],
        deformation: Deformation,
        noise_std: float | Sequence[float],
        device: Device | None = None,
        check: Callable[[], None] | None = None,
        own_shooting: bool = True,
    ):
        """``own_shooting`` False: no shooting of its own on the device (a ``BatchObjective``
        shoots the batch's registrations together)."""
        sources = [source] if isinstance(source, Shape) else list(source)
        targets = [target] if isinstance(target, Shape) else list(target)
        if not sources or len(sources) != len(targets):
            raise InvalidRequest(
                f"{len(sources)} sources and {len(targets)} targets: a registration moves object k onto object k",
                code="bad-registration",
            )
        n = len(sources)
        metrics = per_object(metric, n, "metrics")
        noise = per_object(noise_std, n, "noise_stds")
        bound = bind_objects(metrics, sources, targets)  # as they are when the caller bound them
        self.dim = bound[0].dim
        embedded = [s.embedded(self.dim) for s in sources]
        ends = np.cumsum([0] + [s.n_vertices for s in embedded])
        self.terms = [
            DataTerm(s, slice(int(ends[k]), int(ends[k + 1])), t.embedded(self.dim), b, 1.0 / float(sigma) ** 2)
            for k, (s, t, b, sigma) in enumerate(zip(embedded, targets, bound, noise))
        ]
        self.sources = sources
        self.vertices = embedded[0].vertices if n == 1 else np.concatenate([s.vertices for s in embedded])
        self.deformation, self.device, self.check = deformation, device, check
        self.c = 1.0 / deformation.lengthscale**2
        self.q0 = deformation.initial_points(self.vertices)
        self.evaluations = 0
        self.last_data_terms: list[float] = []
        # the shooting and its reverse on the device (kernels/lddmm.cl); numpy's (compute/lddmm.py)
        # is the reference the tests compare it with, run only without a device
        self.shooting = (
            None
            if device is None or not own_shooting
            else DeviceShooting(
                device, deformation.lengthscale, self.dim, deformation.time_points, len(self.q0), len(self.vertices)
            )
        )

    # a single object's fields, as before several were possible
    source = property(lambda self: self.terms[0].source)
    target = property(lambda self: self.terms[0].target)
    metric = property(lambda self: self.terms[0].metric)
    weight = property(lambda self: self.terms[0].weight)

    def shape_at(self, vertices: np.ndarray, k: int = 0) -> Shape:
        """Object k's source elements on other vertices (its rows, dim)."""
        return self.terms[k].source.moved(vertices, input_dim=self.dim)

    def data(self, vertices: np.ndarray, gradient: bool = True) -> tuple[float, np.ndarray | None]:
        """sum_k w_k D_k of the flowed vertices (all objects' rows) and its gradient with
        respect to them (None without ``gradient``); each D_k kept in ``last_data_terms``.
        With the gradient, the objects under one metric are summed in one launch a term
        (``data_results``)."""
        if gradient:
            return self.combine(data_results([(self, vertices, k) for k in range(len(self.terms))], self.device), True)
        results = [
            engine.squared_distance(
                self.shape_at(vertices[term.rows], k),
                term.target,
                term.metric,
                gradient="none",
                device=self.device,
                self_terms=term.target_terms or (None, None),
                source_first=True,  # the orientation of the evaluations with a gradient
            )
            for k, term in enumerate(self.terms)
        ]
        return self.combine(results, False)

    def known_target_terms(self, k: int) -> dict[str, SelfTerm]:
        """Object k's <T, T> by precision, as far as earlier evaluations summed them."""
        return {p: t[1] for p, t in (self.terms[k].target_terms or {}).items()}

    def combine(self, results: Sequence[engine.DistanceResult], gradient: bool) -> tuple[float, np.ndarray | None]:
        """``data``'s answer from each object's d^2 (and source gradient): the targets'
        self-terms kept for the next evaluation, each D_k in ``last_data_terms``."""
        values, grads = [], []
        for term, res in zip(self.terms, results):
            if term.target_terms is None:
                term.target_terms = {}
            for p, t in res.self_terms_by_precision.items():
                term.target_terms.setdefault(p, (None, t[1]))
            term.precision = res.precision_used
            values.append(res.squared_distance)
            if res.source_gradient is not None:
                grads.append(term.weight * res.source_gradient)
        self.evaluations += 1
        self.last_data_terms = values
        weighted = self.terms[0].weight * values[0]
        for term, v in zip(self.terms[1:], values[1:]):
            weighted = weighted + term.weight * v
        if not gradient:
            return weighted, None
        return weighted, grads[0] if len(grads) == 1 else np.concatenate(grads)

    def diverged(self, q0: np.ndarray, p0: np.ndarray, final: np.ndarray) -> tuple[float, float, float] | None:
        """(J, D, regularity) = (+inf, +inf, p'Kp) where the flow left float64 (momenta so
        large that the vertices are not finite: J is +inf there, not an error), else None."""
        if np.all(np.isfinite(final)):
            return None
        self.last_data_terms = [math.inf] * len(self.terms)
        with np.errstate(over="ignore", invalid="ignore"):  # such momenta's p'Kp may overflow too
            return math.inf, math.inf, lddmm.regularity(q0, p0, self.c)

    def total(self, q0: np.ndarray, p0: np.ndarray, weighted: float) -> tuple[float, float, float]:
        """(J, D, regularity): J = sum_k w_k D_k + p0' K p0, D the objects' D_k summed."""
        D = self.last_data_terms[0]
        for v in self.last_data_terms[1:]:
            D = D + v
        R = lddmm.regularity(q0, p0, self.c)
        return weighted + R, D, R

    def with_regularity(
        self, q0: np.ndarray, p0: np.ndarray, gq: np.ndarray, gp: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """dJ/dq0, dJ/dp0 from the data term's pulled back: p0' K p0's added."""
        rq, rp = lddmm.regularity_grad(q0, p0, self.c)
        return gq + rq, gp + rp

    def value_and_grad(self, q0: np.ndarray, p0: np.ndarray, with_grad: bool = True) -> Evaluation:
        """(J, D, regularity, dJ/dq0, dJ/dp0, final vertices): D the sum of the objects'
        data terms (each in ``last_data_terms``), J = sum_k D_k / sigma_k^2 + regularity."""
        d = self.deformation
        if self.shooting is not None:
            final = self.shooting.shoot(q0, p0, self.vertices, self.check)
        else:
            traj = lddmm.shoot(q0, p0, self.vertices, d.lengthscale, d.time_points, self.check)
            final = traj.final
        off = self.diverged(q0, p0, final)
        if off is not None:
            return *off, None, None, final
        weighted, gD = self.data(final, with_grad)
        J, D, R = self.total(q0, p0, weighted)
        if not with_grad or gD is None:
            return J, D, R, None, None, final
        if self.shooting is not None:
            gq, gp = self.shooting.pullback(gD, self.check)
        else:
            gq, gp = lddmm.pullback(traj, gD, d.lengthscale, self.check)
        return J, D, R, *self.with_regularity(q0, p0, gq, gp), final


class BatchObjective:
    """J and its gradient for a batch of registrations that share one deformation's
    lengthscale and time points (each with its own objects, metrics, noise, control points
    and momenta): their shootings and reverse passes in one launch a pass for all
    (``DeviceShooting``'s batch), their data terms in one launch a term for each metric
    (``engine.source_distances``). Registration b's answers are its own ``Objective``'s, to
    the bit (the batch's padding adds exact zeros; tests/test_registration_batch.py)."""

    def __init__(
        self,
        registrations: Sequence[tuple[Objects, Objects, Metrics | Sequence[Metrics], float | Sequence[float]]],
        deformation: Deformation,
        device: Device,
        check: Callable[[], None] | None = None,
    ):
        if not registrations:
            raise InvalidRequest("a batch of no registrations", code="bad-registration")
        self.objectives = [
            Objective(s, t, m, deformation, sigma, device, check, own_shooting=False)
            for s, t, m, sigma in registrations
        ]
        dims = {o.dim for o in self.objectives}
        if len(dims) > 1:
            raise InvalidRequest(
                f"a batch's registrations move shapes in one dimension; got {sorted(dims)}", code="bad-registration"
            )
        self.dim, self.device, self.check = dims.pop(), device, check
        self.shooting = DeviceShooting(
            device,
            deformation.lengthscale,
            self.dim,
            deformation.time_points,
            max(len(o.q0) for o in self.objectives),
            max(len(o.vertices) for o in self.objectives),
            batch=len(self.objectives),
            sizes=[(len(o.q0), len(o.vertices)) for o in self.objectives],
        )

    def value_and_grad(
        self,
        q0: Sequence[np.ndarray],
        p0: Sequence[np.ndarray],
        with_grad: bool = True,
        vertices: Sequence[np.ndarray] | None = None,
    ) -> list[Evaluation]:
        """``Objective.value_and_grad`` of every registration b at (q0[b], p0[b]), its
        sources' vertices at t = 0 ``vertices[b]`` (all its objects' rows, its own by
        default: an atlas's template moves); with the gradients, ``vertex_gradients[b]`` is
        then J_b's with respect to them (None where J_b is not finite)."""
        objs = self.objectives
        x0 = [o.vertices for o in objs] if vertices is None else list(vertices)
        self.vertex_gradients: list[np.ndarray | None] = [None] * len(objs)
        finals = self.shooting.shoot_batch(q0, p0, x0, self.check)
        off = [o.diverged(q, p, x) for o, q, p, x in zip(objs, q0, p0, finals)]
        live = [b for b in range(len(objs)) if off[b] is None]
        # every object of every registration still finite, those under one metric summed together
        keys = [(b, k) for b in live for k in range(len(objs[b].terms))]
        results = dict(zip(keys, data_results([(objs[b], finals[b], k) for b, k in keys], self.device)))
        data: dict[int, tuple[float, np.ndarray | None]] = {
            b: objs[b].combine([results[(b, k)] for k in range(len(objs[b].terms))], True) for b in live
        }
        totals = {b: objs[b].total(q0[b], p0[b], data[b][0]) for b in live}
        pulled: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(objs)
        if with_grad and live:  # a registration off the map pulls a zero gradient back
            gx = [data[b][1] if b in data else None for b in range(len(objs))]
            back = self.shooting.pullback_batch(
                [np.zeros_like(f) if g is None else g for f, g in zip(finals, gx)], self.check
            )
            pulled = [back[b] if b in data else None for b in range(len(objs))]
            at_start = self.shooting.initial_vertex_gradients()
            self.vertex_gradients = [at_start[b] if b in data else None for b in range(len(objs))]
        out: list[Evaluation] = []
        for b, o in enumerate(objs):
            state = off[b]
            if state is not None:
                out.append((*state, None, None, finals[b]))
                continue
            J, D, R = totals[b]
            grads = pulled[b]
            if grads is None:
                out.append((J, D, R, None, None, finals[b]))
            else:
                out.append((J, D, R, *o.with_regularity(q0[b], p0[b], *grads), finals[b]))
        return out


def data_results(
    members: Sequence[tuple[Objective, np.ndarray, int]], device: Device | None
) -> list[engine.DistanceResult]:
    """Each member (objective, its flowed vertices (all its objects' rows, dim), k)'s d^2 of
    object k with its source gradient: the members under one bound metric in one launch a
    term (``engine.source_distances``: each the bits of its own ``squared_distance`` with
    ``source_first``), the targets' self-terms that earlier evaluations summed reused, each
    term begun in the precision its previous evaluation ended in."""
    groups: dict[BoundMetric, list[int]] = {}
    for i, (o, _, k) in enumerate(members):
        groups.setdefault(o.terms[k].metric, []).append(i)
    out: list[engine.DistanceResult | None] = [None] * len(members)
    for metric, rows in groups.items():
        pairs = [(o.shape_at(x[o.terms[k].rows], k), o.terms[k].target) for o, x, k in (members[i] for i in rows)]
        known = [members[i][0].known_target_terms(members[i][2]) for i in rows]
        start = [members[i][0].terms[members[i][2]].precision for i in rows]
        for i, res in zip(rows, engine.source_distances(pairs, metric, device, known, start)):
            out[i] = res
    done = [r for r in out if r is not None]
    assert len(done) == len(members)  # every member is in one group
    return done


def kernel_powers(q: np.ndarray, c: float, power: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(K^a, K^-a) (n, n) of K(q, q) for ``power`` a (None, None for 0); eigenvalues below
    1e-12 of the largest are raised to it, so that both stay finite."""
    if power == 0:
        return None, None
    w, V = np.linalg.eigh(lddmm.gaussian(q, q, c))
    w = np.maximum(w, 1e-12 * w.max())
    return (V * w**power) @ V.T, (V * w ** (-power)) @ V.T


class Cancelled(Exception):
    pass


def step(iteration: int, J: float, D: float, R: float, t0: float) -> dict[str, Any]:
    """A history's record of one iteration (0 the start): J, the data term, the regularity
    and the seconds since ``t0`` (``time.perf_counter``)."""
    return {"iteration": iteration, "J": J, "data_term": D, "regularity": R, "elapsed_s": time.perf_counter() - t0}


def lbfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    z0: np.ndarray,
    callback: Callable[[np.ndarray], None],
    iterations: int,
    tolerance: float,
) -> tuple[bool, str]:
    """L-BFGS-B on ``fun`` (J and its gradient) from z0 for at most ``iterations``, stopping
    when J decreases by less than ``tolerance`` relatively: (converged, its message); none
    left to do (a resumed run that had done them all) says so."""
    if iterations <= 0:
        return False, "the iterations were all done before the restart"
    with one_blas_thread():  # the device's threads have the cores (host_threads)
        res = minimize(
            fun,
            z0,
            jac=True,
            method="L-BFGS-B",
            callback=callback,
            options={
                "maxiter": iterations,
                "ftol": float(tolerance),
                "gtol": 0.0,
                "maxcor": 10,
                "maxfun": max(20 * iterations, 100),
            },
        )
    return bool(res.success), str(res.message)


def as_uploaded(shape: Shape, vertices: np.ndarray, dim: int) -> np.ndarray:
    """``shape``'s rows of flowed vertices (n, dim) in its upload's columns (a planar shape
    moved in 3D keeps all three)."""
    return np.asarray(shape.full_gradient(vertices) if shape.dim == dim else vertices, float)


def register(
    source: Objects,
    target: Objects,
    metric: Metrics | Sequence[Metrics],
    deformation: Deformation | dict[str, Any],
    noise_std: float | Sequence[float] = 1.0,
    max_iterations: int = 100,
    tolerance: float = 1e-4,
    device: Device | None = None,
    progress: Callable[[dict[str, Any]], bool | None] | None = None,
    momenta: np.ndarray | None = None,
    stop: Callable[[], bool] | None = None,
    resume: Checkpoint | None = None,
    checkpoint: Callable[[Checkpoint], None] | None = None,
) -> Registration:
    """Register ``source`` onto ``target``: minimise J over p0 (and q0 unless frozen) with
    L-BFGS-B from p0 = 0 (or ``momenta``), for at most ``max_iterations`` iterations or until
    J decreases by less than ``tolerance`` relatively. Several objects: ``source`` and
    ``target`` lists of equal length (object k onto object k), ``metric`` and ``noise_std``
    one for all or one an object; the deformed vertices are then a list, one an object.

    ``progress(record)`` is called after every iteration with {iteration, J, data_term,
    regularity}; it returns False to stop (the job is cancelled: ``Cancelled`` is raised).
    ``stop()`` is asked before every time step of every shooting, and True raises
    ``Cancelled`` there: a cancel need not wait for the iteration's end.

    ``checkpoint(state)`` is called after every iteration with what ``resume`` takes to go on
    from there (the iterations done, their history and the current q0 and p0): a resumed
    registration runs the iterations left, its history continued. L-BFGS starts again with
    an empty memory of curvature, so a resumed run's later iterates are not those of an
    uninterrupted one, though their J is comparable (tests/test_registration_resume.py).

    L-BFGS-B works on z with p0 = K(q, q)^a z, K at the starting control points, a by
    ``deformation.momenta_variables`` (a linear change of variables; "momenta": a = 0, on
    p0 itself; "whitened": -1/2, p0'Kp0 = |z|^2; "smoothed": +1/2, steps along the
    kernel-smoothed gradient K g, Deformetrica's Sobolev gradient). bench/optimiser.py
    compares them.
    """
    t0 = time.perf_counter() - (resume.history[-1]["elapsed_s"] if resume is not None else 0.0)
    if not isinstance(deformation, Deformation):
        deformation = Deformation.parse(deformation)
    for sigma in noise_std if isinstance(noise_std, (list, tuple)) else [noise_std]:
        check_noise_std(sigma)

    def check() -> None:
        if stop is not None and stop():
            raise Cancelled

    obj = Objective(source, target, metric, deformation, noise_std, device, check)
    q0 = obj.q0
    n, d = q0.shape
    p_init = np.zeros((n, d)) if momenta is None else np.asarray(momenta, float).reshape(n, d)
    q_start = q0
    if resume is not None:
        p_init = np.asarray(resume.momenta, float).reshape(n, d)
        q_start = np.asarray(resume.control_points, float).reshape(n, d)
    free_q = not deformation.freeze_control_points
    last: dict[str, Any] = {}
    to_p, from_p = kernel_powers(q_start, obj.c, deformation.momenta_power)

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = z[: n * d].reshape(n, d)
        if to_p is not None:
            p = to_p @ p
        q = z[n * d :].reshape(n, d) if free_q else q0
        return q, p

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        q, p = unpack(z)
        try:
            J, D, R, gq, gp, x = obj.value_and_grad(q, p)
        except OutOfRange:
            # a line search's trial step long enough that the flowed shape's sums leave float64:
            # +inf makes the line search step back, as it does where the flow itself overflows
            return math.inf, np.zeros_like(z)
        if gq is None or gp is None or not (math.isfinite(J) and np.all(np.isfinite(gp)) and np.all(np.isfinite(gq))):
            return math.inf, np.zeros_like(z)
        last.update(z=z.copy(), J=J, D=D, R=R, x=x, Ds=list(obj.last_data_terms))
        if to_p is not None:
            gp = to_p @ gp  # symmetric: dJ/dz = (K^a)' dJ/dp0
        g = gp.ravel() if not free_q else np.concatenate([gp.ravel(), gq.ravel()])
        return J, g

    z_init = p_init if from_p is None else from_p @ p_init
    z0 = z_init.ravel() if not free_q else np.concatenate([z_init.ravel(), q_start.ravel()])
    J0, D0, R0, _, _, x0 = obj.value_and_grad(q_start, p_init, with_grad=False)
    if not math.isfinite(J0):
        if not np.all(np.isfinite(x0)):
            raise InvalidRequest(
                "the initial momenta flow the source beyond float64's range: start from smaller momenta",
                code="bad-registration",
            )
        sigmas = ", ".join(f"{s:g}" for s in (noise_std if isinstance(noise_std, (list, tuple)) else [noise_std]))
        raise InvalidRequest(
            f"J = D / noise_std^2 + p'Kp is not a number at the start (D = {D0:.6g}, noise_std = "
            f"{sigmas}): raise noise_std",
            code="bad-registration",
        )
    if resume is None:
        history = [step(0, J0, D0, R0, t0)]
        if progress is not None and progress(history[-1]) is False:
            raise Cancelled
    else:
        history = [dict(h) for h in resume.history]
    best: dict[str, Any] = {"z": z0, "J": J0, "D": D0, "R": R0, "x": x0, "Ds": list(obj.last_data_terms)}

    def callback(zk: np.ndarray) -> None:
        if last.get("z") is None or not np.array_equal(last["z"], zk):
            fun(zk)  # the iterate L-BFGS kept is not the last point it tried
        best.update(z=zk.copy(), J=last["J"], D=last["D"], R=last["R"], x=last["x"], Ds=last["Ds"])
        history.append(step(len(history), last["J"], last["D"], last["R"], t0))
        if checkpoint is not None:
            cq, cp = unpack(zk)
            checkpoint(Checkpoint([dict(h) for h in history], cq.copy(), cp.copy()))
        if progress is not None and progress(history[-1]) is False:
            raise Cancelled

    converged, message = lbfgs(fun, z0, callback, int(max_iterations) - (len(history) - 1), tolerance)
    q, p = unpack(best["z"])
    deformed = [as_uploaded(s, best["x"][t.rows], obj.dim) for s, t in zip(obj.sources, obj.terms)]
    return Registration(
        J=float(best["J"]),
        data_term=float(best["D"]),
        regularity=float(best["R"]),
        control_points=q.copy(),
        momenta=p.copy(),
        deformed_vertices=deformed[0] if isinstance(source, Shape) else deformed,
        data_terms=None if isinstance(source, Shape) else [float(v) for v in best["Ds"]],
        history=history,
        iterations=len(history) - 1,
        evaluations=obj.evaluations,
        converged=converged,
        message=message,
        elapsed_s=time.perf_counter() - t0,
    )
