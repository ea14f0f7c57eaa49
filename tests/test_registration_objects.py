"""Several objects moved by one deformation (Deformetrica's multi-object registration):
J = sum_k D_k / sigma_k^2 + p0' K p0, each object with its own metric and noise, through
the compute layer, the API, the CLI and the client."""

import json
import subprocess
import sys

import numpy as np
import pytest

from service.compute import engine, lddmm
from service.compute.registration import Objective, register
from service.domain.deformation import Deformation
from service.domain.metrics import MetricSpec
from service.domain.shapes import from_arrays, with_vertices

from factories import deform, ellipse, icosphere, write_vtk
from helpers import upload_arrays, wait


def _objects():
    """Two curves and a surface near each other in 3D, and their targets."""
    x, e = ellipse(24)
    big = np.c_[x, np.zeros(len(x))]
    small = np.c_[0.4 * x + [1.6, 0.0], np.full(len(x), 0.2)]
    v, f = icosphere(1)
    ball = 0.3 * v + [0.0, 1.5, 0.0]
    sources = [from_arrays(big, edges=e), from_arrays(small, edges=e), from_arrays(ball, faces=f)]
    targets = [
        from_arrays(deform(big, 0.1, seed=1), edges=e),
        from_arrays(deform(small, 0.05, seed=2), edges=e),
        from_arrays(deform(ball, 0.05, seed=3), faces=f),
    ]
    return sources, targets


METRICS = [
    {"lengthscale": 0.5, "precision": "double"},
    {"lengthscale": 0.3, "metric": "varifold", "precision": "double"},
    {"lengthscale": 0.3, "precision": "double"},
]
NOISE = [0.1, 0.05, 0.2]


def test_j_is_the_sum_of_the_objects_terms_recomputed_from_the_answer(device):
    sources, targets = _objects()
    r = register(sources, targets, METRICS, {"lengthscale": 0.8}, NOISE, 15, 1e-6, device)
    assert isinstance(r.deformed_vertices, list) and len(r.deformed_vertices) == 3 and len(r.data_terms) == 3
    # the geometry: the sources shot along (q0, p0) by the numpy reference
    x0 = np.concatenate([s.embedded(3).vertices for s in sources])
    flowed = lddmm.shoot(r.control_points, r.momenta, x0, 0.8, 20).final
    ends = np.cumsum([0] + [s.n_vertices for s in sources])
    data = []
    for k, (s, t, m) in enumerate(zip(sources, targets, METRICS)):
        got = r.deformed_vertices[k]
        np.testing.assert_allclose(got, flowed[ends[k] : ends[k + 1]], rtol=0, atol=1e-9)
        data.append(engine.squared_distance(with_vertices(s, got), t, m, gradient="none").squared_distance)
    regularity = lddmm.regularity(r.control_points, r.momenta, 1.0 / 0.8**2)
    J = sum(d / sigma**2 for d, sigma in zip(data, NOISE)) + regularity
    assert J == pytest.approx(r.J, rel=1e-9)
    assert r.data_terms == pytest.approx(data, rel=1e-9) and r.data_term == pytest.approx(sum(data), rel=1e-9)
    assert r.regularity == pytest.approx(regularity, rel=1e-12)
    assert r.J < r.history[0]["J"]


def test_one_object_as_a_list_is_the_single_registration_to_the_bit(device):
    sources, targets = _objects()
    one = register(sources[0], targets[0], METRICS[0], {"lengthscale": 0.8}, NOISE[0], 10, 1e-6, device)
    listed = register(sources[:1], targets[:1], [METRICS[0]], {"lengthscale": 0.8}, [NOISE[0]], 10, 1e-6, device)
    assert listed.J == one.J and np.array_equal(listed.momenta, one.momenta)
    assert np.array_equal(listed.deformed_vertices[0], one.deformed_vertices)
    assert [h["J"] for h in listed.history] == [h["J"] for h in one.history]


def test_objects_under_one_metric_are_summed_in_one_launch_with_their_own_bits(device):
    """Deformetrica's Registration2 has six curves under one metric: their data terms are one
    launch an evaluation (engine.source_distances), each D_k and its gradient the bits of
    its own squared distance; two metrics, two launches."""
    x, e = ellipse(24)
    sources = [from_arrays(s * x + [2.0 * k, 0.0], edges=e) for k, s in enumerate((1.0, 0.5, 0.8, 0.3))]
    targets = [from_arrays(deform(s.vertices, 0.05, seed=k), edges=e) for k, s in enumerate(sources)]
    metric = {"lengthscale": 0.5, "precision": "double"}
    d = Deformation.parse({"lengthscale": 0.8, "time_points": 6})
    rng = np.random.default_rng(4)
    for metrics, launches in ((metric, 1), ([metric, METRICS[1]] * 2, 2)):
        obj = Objective(sources, targets, metrics, d, [0.1, 0.2, 0.1, 0.3], device)
        p0 = 0.2 * rng.normal(size=obj.q0.shape)
        obj.value_and_grad(obj.q0, p0)  # the targets' self-terms, summed once
        final = obj.shooting.shoot(obj.q0, p0, obj.vertices)
        before = device.launches
        weighted, grad = obj.data(final)
        assert device.launches - before == launches
        for k, term in enumerate(obj.terms):
            alone = engine.squared_distance(
                obj.shape_at(final[term.rows], k),
                term.target,
                term.metric,
                gradient="source",
                device=device,
                source_first=True,
            )
            assert obj.last_data_terms[k] == alone.squared_distance
            assert np.array_equal(grad[term.rows], term.weight * alone.source_gradient)
        assert weighted == sum(t.weight * v for t, v in zip(obj.terms, obj.last_data_terms))


def test_the_control_points_default_to_a_grid_over_every_source():
    sources, targets = _objects()
    d = Deformation.parse({"lengthscale": 0.8})
    obj = Objective(sources, targets, METRICS, d, NOISE)
    every = np.concatenate([s.embedded(3).vertices for s in sources])
    assert np.array_equal(obj.q0, d.initial_points(every))


def test_the_gradient_of_a_several_object_j_matches_finite_differences(device):
    sources, targets = _objects()
    metrics = [MetricSpec.parse(m) for m in METRICS]
    obj = Objective(sources, targets, metrics, Deformation.parse({"lengthscale": 0.8, "spacing": 0.9}), NOISE, device)
    rng = np.random.default_rng(0)
    q0 = obj.q0 + 0.05 * rng.normal(size=obj.q0.shape)
    p0 = 0.3 * rng.normal(size=q0.shape)
    J, D, R, gq, gp, _ = obj.value_and_grad(q0, p0)
    assert J == pytest.approx(sum(d / s**2 for d, s in zip(obj.last_data_terms, NOISE)) + R, rel=1e-14)
    eps = 1e-5
    for grad, which in ((gp, "p"), (gq, "q")):
        for _ in range(2):
            v = rng.normal(size=q0.shape)
            shift = (lambda t: (q0 + t * v, p0)) if which == "q" else (lambda t: (q0, p0 + t * v))
            fd = (obj.value_and_grad(*shift(eps), False)[0] - obj.value_and_grad(*shift(-eps), False)[0]) / (2 * eps)
            assert float(np.sum(grad * v)) == pytest.approx(fd, rel=2e-6, abs=1e-6 * np.abs(grad).sum()), which


def test_lists_of_unequal_lengths_are_refused():
    sources, targets = _objects()
    from service.domain.errors import InvalidRequest

    with pytest.raises(InvalidRequest, match="3 sources and 2 targets"):
        Objective(sources, targets[:2], METRICS, Deformation.parse({"lengthscale": 0.8}), 1.0)
    with pytest.raises(InvalidRequest, match="2 noise_stds for 3 objects"):
        Objective(sources, targets, METRICS, Deformation.parse({"lengthscale": 0.8}), [1.0, 2.0])


def _pairs(client):
    x, e = ellipse(24)
    small = 0.4 * x + [1.6, 0.0]
    sources = [upload_arrays(client, x, e)["id"], upload_arrays(client, small, e)["id"]]
    targets = [
        upload_arrays(client, deform(x, 0.1, seed=1), e)["id"],
        upload_arrays(client, deform(small, 0.05, seed=2), e)["id"],
    ]
    return sources, targets


def test_a_registration_of_several_objects_through_the_api(client):
    sources, targets = _pairs(client)
    metrics = [{"lengthscale": 0.3}, {"lengthscale": 0.2, "metric": "varifold"}]
    body = {
        "source": sources,
        "target": targets,
        "metric": metrics,
        "noise_std": [0.1, 0.05],
        "deformation": {"lengthscale": 0.6},
        "max_iterations": 8,
        "store_result": True,
    }
    job = client.post("/registrations", json=body).json()["job_id"]
    status = wait(client, job)
    assert status["status"] == "succeeded" and status["progress"]["max_iterations"] == 8
    res = client.get(f"/jobs/{job}/result").json()
    assert res["source"] == sources and res["target"] == targets and res["noise_std"] == [0.1, 0.05]
    assert [m["metric"] for m in res["metric"]] == ["currents", "varifold"]
    assert len(res["deformed_vertices"]) == 2 and len(res["shape_id"]) == 2 and len(res["data_terms"]) == 2
    assert res["J"] == pytest.approx(
        res["data_terms"][0] / 0.1**2 + res["data_terms"][1] / 0.05**2 + res["regularity"], rel=1e-12
    )
    for sid, v in zip(res["shape_id"], res["deformed_vertices"]):
        geometry = client.get(f"/shapes/{sid}/geometry").json()
        np.testing.assert_allclose(geometry["vertices"], v, rtol=1e-12)
    # one object: answers as before, the same J as the single form
    single = {**body, "source": sources[0], "target": targets[0], "metric": metrics[0], "noise_std": 0.1}
    one = client.get(
        f"/jobs/{wait(client, client.post('/registrations', json=single).json()['job_id'])['job_id']}/result"
    )
    listed = {**single, "source": [sources[0]], "target": [targets[0]]}
    as_list = client.post("/registrations", json=listed).json()["job_id"]
    two = client.get(f"/jobs/{wait(client, as_list)['job_id']}/result").json()
    assert isinstance(one.json()["source"], str) and "data_terms" not in one.json()
    assert two["J"] == one.json()["J"] and two["deformed_vertices"][0] == one.json()["deformed_vertices"]


@pytest.mark.parametrize(
    "change, detail",
    [
        ({"target": "ONE"}, "2 sources and 1 targets"),
        ({"metric": [{"lengthscale": 0.3}]}, "1 metrics for 2 objects"),
        ({"noise_std": [0.1, 0.2, 0.3]}, "3 noise_std values for 2 objects"),
        ({"noise_std": [0.1, -1.0]}, "noise_std.1: Input should be greater than 0"),
        ({"metric": [{"lengthscale": 0.3}, {"lengthscale": -2}]}, "metric 1: lengthscale must be a positive number"),
        ({"source": []}, "source: List should have at least 1 item"),
    ],
)
def test_several_objects_that_do_not_fit_together_are_refused_by_name(client, change, detail):
    sources, targets = _pairs(client)
    body = {"source": sources, "target": targets, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 0.6}}
    body.update({k: (targets[0] if v == "ONE" else v) for k, v in change.items()})
    r = client.post("/registrations", json=body)
    assert r.status_code == 422 and detail in r.json()["detail"], r.json()
    assert client.get("/jobs").json()["jobs"] == []


def test_the_cli_registers_several_objects(tmp_path):
    x, e = ellipse(24)
    small = 0.4 * x + [1.6, 0.0]
    files = {}
    for name, (v, el) in {
        "a": (x, e),
        "b": (small, e),
        "ta": (deform(x, 0.1, seed=1), e),
        "tb": (deform(small, 0.05, seed=2), e),
    }.items():
        files[name] = tmp_path / f"{name}.vtk"
        write_vtk(files[name], np.c_[v, np.zeros(len(v))], np.asarray(el).tolist())
    out = [tmp_path / "a-out.vtk", tmp_path / "b-out.vtk"]
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "service",
            "register",
            "--source",
            files["a"],
            "--target",
            files["ta"],
            "--source",
            files["b"],
            "--target",
            files["tb"],
            "--lengthscale",
            "0.3",
            "--deformation-lengthscale",
            "0.6",
            "--noise-std",
            "0.1",
            "0.05",
            "--max-iterations",
            "5",
            "-o",
            out[0],
            "-o",
            out[1],
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert len(summary["data_terms"]) == 2 and summary["output"] == [str(p) for p in out]
    assert all(p.exists() for p in out)
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "service",
            "register",
            "--source",
            files["a"],
            "--lengthscale",
            "0.3",
            "--deformation-lengthscale",
            "0.6",
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "1 sources and 0 targets" in bad.stderr
