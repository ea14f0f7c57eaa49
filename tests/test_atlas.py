"""The deterministic atlas (compute/atlas.py) and the population statistics
(compute/statistics.py): the gradient against central differences, a known cohort
recovered, J recomputed from the answer, the modes, kernel PCA and the medoid against
direct numpy computations, the orientation report, checkpoint and resume."""

import numpy as np
import pytest
import trimesh

from service.compute import atlas, engine, lddmm, statistics
from service.domain.deformation import Deformation
from service.domain.errors import InvalidRequest
from service.domain.metrics import MetricSpec
from service.domain.shapes import from_arrays

CURRENTS = {"metric": "currents", "lengthscale": 0.3, "precision": "double"}


def ellipse(n=40, scale=1.0):
    t = np.linspace(0, 2 * np.pi, n + 1)[:-1]
    edges = np.c_[np.arange(n), (np.arange(n) + 1) % n]
    return np.c_[np.cos(t), 0.6 * np.sin(t)] * scale, edges, t


def known_cohort(amplitudes=(-1.0, -0.5, 0.0, 0.5, 1.0), lengthscale=0.5):
    """Subjects shot from an ellipse along one known direction: momenta normal to the curve
    at ten control points on it, a * direction for each amplitude a."""
    base, edges, t = ellipse()
    sel = np.arange(0, 40, 4)
    q = base[sel]
    normals = np.c_[0.6 * np.cos(t[sel]), np.sin(t[sel])]
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    direction = 0.15 * normals * np.cos(2 * t[sel])[:, None]
    deformation = Deformation.parse(
        {"lengthscale": lengthscale, "control_points": q.tolist(), "time_points": 6, "freeze_control_points": True}
    )
    subjects = [from_arrays(lddmm.shoot(q, a * direction, base, lengthscale, 6).final, edges=edges) for a in amplitudes]
    return base, edges, q, direction, deformation, subjects


def curve_problem(device, base, edges, subjects, deformation, **options):
    """The atlas objective of a curve template (base, edges) and its subjects under CURRENTS,
    noise 0.1."""
    return atlas.AtlasObjective(
        [from_arrays(base, edges=edges)], subjects, [MetricSpec.parse(CURRENTS)], [0.1], deformation, device, **options
    )


@pytest.mark.parametrize("template_gradient", ["sobolev", "plain"])
@pytest.mark.parametrize("frozen", [False, True], ids=["free-control-points", "frozen-control-points"])
@pytest.mark.parametrize("variables", ["momenta", "whitened"])
def test_the_atlas_gradient_is_central_differences(device, template_gradient, frozen, variables):
    base, edges, _ = ellipse(20)
    rng = np.random.default_rng(0)
    subjects = [[from_arrays(base * (1 + 0.1 * k) + 0.05 * rng.normal(size=base.shape), edges=edges)] for k in range(3)]
    deformation = Deformation.parse(
        {
            "lengthscale": 0.6,
            "spacing": 0.6,
            "time_points": 5,
            "freeze_control_points": frozen,
            "momenta_variables": variables,
        }
    )
    problem = curve_problem(device, base, edges, subjects, deformation, template_gradient=template_gradient)
    z = problem.start() + 0.01 * rng.normal(size=problem.start().shape)
    J, g, _ = problem.fun(z)
    e = problem.ends
    # momenta of two subjects, template variables, control points (when free)
    picks = [1, e[1] - 1, e[1] + 3, e[2] - 1] + ([e[2] + 1, len(z) - 1] if not frozen else [])
    assert len(g) == len(z) and (len(z) == e[2]) == frozen
    for i in picks:
        step = np.zeros_like(z)
        step[i] = 1e-6
        fd = (problem.fun(z + step)[0] - problem.fun(z - step)[0]) / 2e-6
        assert abs(g[i] - fd) <= 1e-7 * np.abs(g).max(), i


def test_the_atlas_gradient_on_surfaces_in_3d(device):
    s = trimesh.creation.icosphere(subdivisions=1)
    x = np.asarray(s.vertices)
    rng = np.random.default_rng(3)
    subjects = [[from_arrays(x * (1 + 0.1 * k) + 0.03 * rng.normal(size=x.shape), faces=s.faces)] for k in range(2)]
    problem = atlas.AtlasObjective(
        [from_arrays(x, faces=s.faces)],
        subjects,
        [
            MetricSpec.parse(
                {"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.5, "precision": "double"}
            )
        ],
        [0.2],
        Deformation.parse({"lengthscale": 0.8, "spacing": 1.0, "time_points": 4}),
        device,
    )
    z = problem.start() + 0.01 * rng.normal(size=problem.start().shape)
    J, g, _ = problem.fun(z)
    for i in (0, problem.ends[1] + 5, problem.ends[2] + 2):
        step = np.zeros_like(z)
        step[i] = 1e-6
        fd = (problem.fun(z + step)[0] - problem.fun(z - step)[0]) / 2e-6
        assert abs(g[i] - fd) <= 1e-7 * np.abs(g).max()


@pytest.mark.parametrize("sobolev_lengthscale", [None, 0.25])
def test_the_sobolev_template_moves_by_the_gaussian_of_the_sobolev_width_over_root_two(device, sobolev_lengthscale):
    """T = T0 + S a / N, S the Gaussian Gram matrix of T0 of lengthscale l_s / sqrt(2) (l_s
    the Sobolev kernel's, by default the deformation's), so that a step S S g / N^2 is
    smoothed as Deformetrica's K_s g is: S S is a multiple of K_s where the vertices are even
    and the shape flat at the kernel's scale."""
    base, edges, _ = ellipse(60)
    subjects = [[from_arrays(base * (1 + 0.1 * k), edges=edges)] for k in range(3)]
    deformation = Deformation.parse({"lengthscale": 0.4, "spacing": 0.6, "time_points": 5})
    problem = curve_problem(device, base, edges, subjects, deformation, sobolev_lengthscale=sobolev_lengthscale)
    a = np.random.default_rng(2).normal(size=base.shape)
    ls = sobolev_lengthscale or 0.4
    S = lddmm.gaussian(base, base, 2.0 / ls**2)
    z = problem.start()
    z[problem.ends[1] : problem.ends[2]] = a.ravel()
    assert np.allclose(problem.unpack(z)[1], base + S @ a / 3, rtol=0, atol=1e-12)
    # on a evenly sampled curve that is flat at the kernel's scale (a circle of radius 5,
    # spacing 0.1): S S and K_s as functions of the distance
    t = np.linspace(0, 2 * np.pi, 315, endpoint=False)
    circle = 5 * np.c_[np.cos(t), np.sin(t)]
    SS = lddmm.gaussian(circle, circle, 2.0 / ls**2) @ lddmm.gaussian(circle, circle, 2.0 / ls**2)
    Ks = lddmm.gaussian(circle, circle, 1.0 / ls**2)
    scale = np.sum(SS * Ks) / np.sum(Ks * Ks)
    assert np.abs(SS - scale * Ks).max() < 1e-3 * SS.max()


def test_a_cohort_of_known_deformations_is_recovered(device):
    """Five subjects shot from an ellipse along one direction (amplitudes -1 .. 1): from a
    template 10% too large, run to convergence, the atlas finds a template within 0.01 of
    the ellipse (a curve's vertices may slide along it: measured as the distance to the true
    curve; the subjects span 0.15; measured 0.0006 with the Sobolev gradient), J no higher than
    1.02 times J at the truth (measured: 0.9996 times), the first mode the direction
    (cosine in the K-metric above 0.9) explaining above 99% of the variance."""
    base, edges, q, direction, deformation, subjects = known_cohort()
    res = atlas.build_atlas(
        from_arrays(base * 1.1, edges=edges),
        subjects,
        CURRENTS,
        deformation,
        0.05,
        device,
        max_iterations=500,
        tolerance=1e-9,
    )
    dense = ellipse(4000)[0]
    distance = np.sqrt(((res.template[0][:, None, :] - dense[None]) ** 2).sum(-1)).min(axis=1).max()
    assert distance < 0.01
    truth = atlas.AtlasObjective(
        [from_arrays(base, edges=edges)],
        [[s] for s in subjects],
        [MetricSpec.parse(CURRENTS)],
        [0.05],
        deformation,
        device,
        freeze_template=True,
    ).evaluate(np.stack([a * direction for a in (-1.0, -0.5, 0.0, 0.5, 1.0)]), base, q, False)
    assert res.J <= 1.02 * truth["J"]
    K = lddmm.gaussian(q, q, 1 / 0.5**2)
    unit = direction / np.sqrt(np.sum(direction * (K @ direction)))
    first = res.modes.directions[0]
    assert np.isclose(np.sum(first * (K @ first)), 1.0)
    assert abs(np.sum(first * (K @ unit))) > 0.9
    assert res.modes.components.explained_variance[0] > 0.99
    assert np.allclose(res.modes.components.scores.sum(axis=0), 0.0, atol=1e-9 * np.abs(res.momenta).max())


def test_j_is_recomputed_from_the_answer(device):
    """J, each subject's D and p'Kp from the returned template, control points and momenta,
    by the numpy shooting and the distance engine."""
    base, edges, q, direction, deformation, subjects = known_cohort((-1.0, 0.3, 1.0))
    deformation = Deformation.parse({**deformation.to_dict(), "freeze_control_points": False})
    res = atlas.build_atlas(
        from_arrays(base, edges=edges), subjects, CURRENTS, deformation, 0.05, device, max_iterations=15
    )
    template = from_arrays(res.template[0], edges=edges)
    total = 0.0
    for i, subject in enumerate(subjects):
        p = res.momenta[i]
        final = lddmm.shoot(res.control_points, p, template.vertices, 0.5, 6).final
        assert np.allclose(final, res.deformed[i][0], atol=1e-10)
        D = engine.squared_distance(template.moved(final), subject, CURRENTS, gradient="none", device=device)
        R = lddmm.regularity(res.control_points, p, 1 / 0.25)
        assert np.isclose(D.squared_distance, res.subject_data_terms[i][0], rtol=1e-9)
        assert np.isclose(R, res.subject_regularity[i], rtol=1e-9)
        total += D.squared_distance / 0.05**2 + R
    assert np.isclose(total, res.J, rtol=1e-9)
    assert res.history[0]["J"] > res.J and res.iterations == len(res.history) - 1


def test_several_objects_one_deformation_a_subject(device):
    base, edges, _ = ellipse(24)
    inner = base * 0.5
    subjects = [
        [from_arrays(base * s, edges=edges), from_arrays(inner * s + [0.05, 0], edges=edges)] for s in (0.9, 1.1)
    ]
    res = atlas.build_atlas(
        [from_arrays(base, edges=edges), from_arrays(inner, edges=edges)],
        subjects,
        [CURRENTS, {"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.2}],
        {"lengthscale": 0.6, "spacing": 0.6, "time_points": 5},
        [0.1, 0.05],
        device,
        max_iterations=10,
    )
    out = res.to_dict(several=True)
    assert len(out["template_vertices"]) == 2 and len(out["subjects"][0]["deformed_vertices"]) == 2
    assert len(out["subjects"][1]["data_terms"]) == 2
    assert out["J"] < res.history[0]["J"]
    assert all(np.all(np.isfinite(np.asarray(v))) for v in out["template_vertices"])


def test_modes_of_a_cohort_along_one_direction_and_their_meshes(device):
    base, edges, q, direction, deformation, subjects = known_cohort()
    res = atlas.build_atlas(
        from_arrays(base, edges=edges),
        subjects,
        CURRENTS,
        deformation,
        0.05,
        device,
        freeze_template=True,
        max_iterations=100,
    )
    stats = res.statistics()
    ev = np.asarray(stats["explained_variance"])
    assert np.all(np.diff(ev) <= 0) and ev.sum() <= 1 + 1e-12 and ev[0] > 0.99
    assert len(stats["scores"]) == 5 and len(stats["scores"][0]) == len(ev) <= 4
    meshes = stats["modes"][0]["meshes"]
    assert [m["sd"] for m in meshes] == [-2.0, -1.0, 1.0, 2.0]
    for m in meshes:
        v = np.asarray(m["vertices"][0])
        assert v.shape == base.shape and np.all(np.isfinite(v))
        from_arrays(v, edges=edges)  # a valid curve
    # +-2 sd lie on either side of the template, as far as the subjects at -1 and +1 do
    plus, minus = (np.asarray(meshes[i]["vertices"][0]) for i in (3, 0))
    assert np.abs(plus - base).max() > 0.5 * np.abs(subjects[-1].vertices - base).max()
    assert np.abs(plus - base).max() == pytest.approx(np.abs(minus - base).max(), rel=0.3)


def test_a_template_oriented_against_its_subjects_is_found_and_flipped(device):
    base, edges, _ = ellipse(30)
    subjects = [from_arrays(base * s, edges=edges) for s in (0.9, 1.0, 1.1)]
    backwards = from_arrays(base, edges=edges[:, ::-1])
    report = atlas.orientation_report([backwards], [[s] for s in subjects], [MetricSpec.parse(CURRENTS)], device)
    assert report == [{"object": 0, "orientation": "against", "subjects_against": 3}]
    unoriented = MetricSpec.parse({"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.3})
    assert atlas.orientation_report([backwards], [[s] for s in subjects], [unoriented], device)[0]["orientation"] == (
        "not-compared"
    )
    kw = dict(deformation={"lengthscale": 0.6, "spacing": 0.6, "time_points": 4}, noise_std=0.1, device=device)
    kept = atlas.build_atlas(backwards, subjects, CURRENTS, max_iterations=5, **kw)
    fixed = atlas.build_atlas(backwards, subjects, CURRENTS, max_iterations=5, orient_template=True, **kw)
    assert kept.orientation[0]["orientation"] == "against" and fixed.orientation[0]["flipped"] is True
    assert fixed.J < 0.5 * kept.J


def test_an_atlas_resumes_from_its_checkpoint(device):
    base, edges, q, direction, deformation, subjects = known_cohort()
    kept = []
    kw = dict(deformation=deformation, noise_std=0.05, device=device)
    atlas.build_atlas(
        from_arrays(base * 1.1, edges=edges), subjects, CURRENTS, max_iterations=6, checkpoint=kept.append, **kw
    )
    state = atlas.AtlasCheckpoint.from_dict(kept[3].to_dict())
    resumed = atlas.build_atlas(
        from_arrays(base * 1.1, edges=edges), subjects, CURRENTS, max_iterations=10, resume=state, **kw
    )
    assert [h["iteration"] for h in resumed.history][:5] == [0, 1, 2, 3, 4]
    assert resumed.history[:5] == kept[3].history  # iterations 0 .. 4
    assert resumed.J <= kept[3].history[-1]["J"]


def test_bad_atlases_are_refused(device):
    base, edges, _ = ellipse(12)
    T = from_arrays(base, edges=edges)
    d = {"lengthscale": 0.6}
    with pytest.raises(InvalidRequest, match="2 objects and the template 1"):
        atlas.build_atlas(T, [[T, T]], CURRENTS, d, device=device)
    with pytest.raises(InvalidRequest, match="template_gradient"):
        atlas.build_atlas(T, [T], CURRENTS, d, device=device, template_gradient="smooth")
    with pytest.raises(InvalidRequest, match="noise_std"):
        atlas.build_atlas(T, [T], CURRENTS, d, noise_std=-1, device=device)


def test_kernel_pca_and_the_medoid_against_numpy():
    """From squared distances of explicit vectors (their currents' stand-ins): the centred
    Gram matrix, its components and the medoid, as numpy computes them directly."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=(9, 4)) * [3.0, 1.0, 0.5, 0.1]
    d2 = ((v[:, None] - v[None]) ** 2).sum(-1)
    c = v - v.mean(axis=0)
    comp = statistics.components(statistics.gram_from_distances(d2))
    w = np.linalg.svd(c, compute_uv=False) ** 2
    assert np.allclose(comp.eigenvalues, w[: len(comp.eigenvalues)])
    assert len(comp.eigenvalues) == 4
    assert np.allclose(comp.explained_variance, w / w.sum())
    # scores are the centred vectors' coordinates on their principal axes, up to sign
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    assert np.allclose(np.abs(comp.scores), np.abs(c @ vt.T))
    assert np.allclose(comp.scores.sum(axis=0), 0.0)
    assert statistics.medoid(d2) == int(np.argmin(d2.sum(axis=1)))
    near = statistics.nearest(d2, 3)
    for i in range(9):
        others = [j for j in np.argsort(d2[i], kind="stable") if j != i]
        assert list(near[i]) == others[:3]
