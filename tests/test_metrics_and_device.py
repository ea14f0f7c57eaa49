"""Metric specifications, incompatible shapes, and the OpenCL device the engine runs on."""

import os
import subprocess
import sys

import pytest

from service.compute import engine
from service.domain.metric_schema import METRICS
from service.domain.metrics import IncompatibleShapes, MetricError, MetricSpec

from factories import disk2d, ellipse, helix, icosphere, shape


def test_defaults_are_filled_in_and_options_kept_to_their_metric():
    assert MetricSpec.parse({"lengthscale": 5}).to_dict() == {
        "metric": "currents",
        "kernel": "gaussian",
        "lengthscale": 5.0,
        "precision": "auto",
    }
    assert MetricSpec.parse({"metric": "varifold", "lengthscale": [1, 4]}).to_dict() == {
        "metric": "varifold",
        "kernel": "gaussian",
        "lengthscale": [4.0, 1.0],
        "orientation": "oriented",
        "normal_lengthscale": 0.5,
        "precision": "auto",
    }
    nc = MetricSpec.parse({"metric": "normal_cycles", "lengthscale": 2})
    assert nc.for_kind("curve").to_dict() == {
        "metric": "normal_cycles",
        "kernel": "gaussian",
        "lengthscale": 2.0,
        "normalization": "seed",
        "precision": "auto",
    }
    assert nc.for_kind("surface").to_dict() == {
        "metric": "normal_cycles",
        "kernel": "gaussian",
        "lengthscale": 2.0,
        "quadrature": "midpoint",
        "precision": "auto",
    }
    # the same metric written two ways has one key
    assert MetricSpec.parse({"lengthscale": [2, 1]}).key() == MetricSpec.parse({"lengthscale": [1.0, 2.0]}).key()


@pytest.mark.parametrize(
    "obj,field,message",
    [
        ({}, "lengthscale", "lengthscale is required (a number or a list of numbers, > 0)"),
        ({"lengthscale": 0}, "lengthscale", "lengthscale must be a positive number; got 0"),
        ({"lengthscale": -1.5}, "lengthscale", "lengthscale must be a positive number; got -1.5"),
        ({"lengthscale": "5"}, "lengthscale", "lengthscale must be a positive number; got '5'"),
        ({"lengthscale": []}, "lengthscale", "lengthscale list is empty"),
        ({"lengthscale": [1, float("nan")]}, "lengthscale", "lengthscale must be a positive number; got nan"),
        (
            {"lengthscale": 1, "metric": "foo"},
            "metric",
            "metric must be one of currents, normal_cycles, varifold, measure; got 'foo'",
        ),
        ({"lengthscale": 1, "kernel": "laplace"}, "kernel", "kernel must be one of gaussian, cauchy; got 'laplace'"),
        (
            {"lengthscale": 1, "precision": "half"},
            "precision",
            "precision must be one of auto, single, double; got 'half'",
        ),
        (
            {"lengthscale": 1, "orientation": "unoriented"},
            "orientation",
            "orientation applies to metric 'varifold' only",
        ),
        (
            {"lengthscale": 1, "metric": "varifold", "orientation": "unoriented", "normal_lengthscale": 1},
            "normal_lengthscale",
            "normal_lengthscale applies to the oriented varifold only",
        ),
        (
            {"lengthscale": 1, "metric": "varifold", "normal_lengthscale": 0},
            "normal_lengthscale",
            "normal_lengthscale must be a positive number; got 0",
        ),
        (
            {"lengthscale": 1, "normalization": "exact"},
            "normalization",
            "normalization applies to metric 'normal_cycles' only",
        ),
        (
            {"lengthscale": 1, "metric": "normal_cycles", "quadrature": "simpson"},
            "quadrature",
            "quadrature must be one of midpoint, gauss2; got 'simpson'",
        ),
        (
            {"lengthscale": 1, "sigma": 2},
            "sigma",
            "unknown metric field(s): sigma; kernels here take a lengthscale l "
            "in exp(-r^2 / (2 l^2)): for exp(-r^2 / sigma^2) (Deformetrica, KeOps) use lengthscale = sigma / sqrt(2)",
        ),
        ({"lengthscale": 1, "foo": 2, "bar": 1}, "bar", "unknown metric field(s): bar, foo"),
        ({"lengthscale": True}, "lengthscale", "lengthscale must be a positive number; got True"),
        ({"lengthscale": [1] * 17}, "lengthscale", "lengthscale lists hold at most 16 scales; got 17"),
        ({"lengthscale": 1, "metric": 3}, "metric", f"metric must be one of {', '.join(METRICS)}; got 3"),
        ({"lengthscale": 1, "quadrature": "gauss2"}, "quadrature", "quadrature applies to metric 'normal_cycles' only"),
    ],
)
def test_bad_specs(obj, field, message):
    with pytest.raises(MetricError) as err:
        MetricSpec.parse(obj)
    assert (err.value.field, str(err.value)) == (field, message)


def test_incompatible_shapes_are_refused(device):
    surf, c2, c3 = shape(*icosphere(1)), shape(*ellipse(10)), shape(*helix(10))
    with pytest.raises(IncompatibleShapes, match="cannot compare a surface with a curve"):
        engine.squared_distance(surf, c3, {"lengthscale": 1}, device=device)
    # a planar curve against a 3D one is compared in 3D (tests/test_collections.py)
    assert engine.squared_distance(c2, c3, {"lengthscale": 1}, device=device).squared_distance > 0
    disk = shape(*disk2d(8))
    with pytest.raises(MetricError, match="normal cycles of planar \\(2D\\) surfaces are not defined"):
        engine.squared_distance(disk, disk, {"metric": "normal_cycles", "lengthscale": 1}, device=device)
    with pytest.raises(ValueError, match="gradient must be one of none, source, both"):
        engine.squared_distance(c2, c2, {"lengthscale": 1}, gradient="target", device=device)


def test_runs_on_pocl_cpu_and_builds_each_program_once(device):
    assert "portable computing language" in device.info.platform.lower()
    assert device.is_cpu and device.info.compute_units >= 1
    s = shape(*icosphere(1))
    engine.self_energy(s, {"lengthscale": 0.7, "kernel": "cauchy"}, device)
    built = len(device._kernels)
    for ls in (0.3, 0.5, 0.9):  # lengthscales are arguments, not build defines
        engine.self_energy(s, {"lengthscale": ls, "kernel": "cauchy"}, device)
    assert len(device._kernels) == built


@pytest.mark.slow
def test_missing_device_is_one_clear_sentence():
    env = dict(os.environ, CURRENTS_OPENCL_PLATFORM="no-such-platform")
    code = "from service.compute.device import default_device; default_device()"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(
        "service.domain.errors.NoDeviceError: No OpenCL device with float64 support matching "
        "platform='no-such-platform'"
    )
    assert "looked for the PoCL CPU device from the 'pocl-binary-distribution' package" in last


def test_cpu_allowance_follows_the_cgroup_quota(tmp_path, monkeypatch):
    from service.settings import cpu_allowance

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cpu_allowance(tmp_path) == 64  # no quota: the affinity set
    (tmp_path / "cpu.max").write_text("250000 100000\n")
    assert cpu_allowance(tmp_path) == 3  # 2.5 CPUs -> 3 threads
    (tmp_path / "cpu.max").unlink()
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert cpu_allowance(tmp_path) == 1  # cgroup v1


def test_pocl_threads_setting_is_passed_on(monkeypatch):
    from service.settings import Settings

    # set first, then removed: delenv alone records nothing where the variable is absent, and
    # the 3 below would stay in the environment of every later test (and the servers they start)
    monkeypatch.setenv("POCL_MAX_PTHREAD_COUNT", "0")
    monkeypatch.delenv("POCL_MAX_PTHREAD_COUNT")
    Settings(pocl_threads=3).apply_pocl_environment()
    assert os.environ["POCL_MAX_PTHREAD_COUNT"] == "3"


def test_options_of_the_other_kind_of_shape_are_refused(device):
    curve, surf = shape(*ellipse(10)), shape(*icosphere(1))
    with pytest.raises(MetricError, match="quadrature applies to normal cycles of surfaces; these shapes are curves"):
        engine.squared_distance(
            curve, curve, {"metric": "normal_cycles", "lengthscale": 1, "quadrature": "midpoint"}, device=device
        )
    with pytest.raises(MetricError, match="normalization applies to normal cycles of curves"):
        engine.squared_distance(
            surf, surf, {"metric": "normal_cycles", "lengthscale": 1, "normalization": "exact"}, device=device
        )
    r = engine.squared_distance(curve, curve, {"metric": "normal_cycles", "lengthscale": 1}, device=device)
    assert r.metric.to_dict()["normalization"] == "seed" and "quadrature" not in r.metric.to_dict()


def test_the_metric_is_not_an_object():
    for bad in (5, "currents", [1.0]):
        with pytest.raises(MetricError) as err:
            MetricSpec.parse(bad)
        assert (
            err.value.field == "metric"
            and str(err.value) == f"the metric must be an object with a lengthscale; got {bad!r}"
        )


def test_layouts_and_small_packs_are_kept_and_give_the_bits_of_fresh_ones(device):
    import numpy as np

    from service.compute import device as device_module
    from service.domain.metrics import plan

    x, f = icosphere(2)
    S, T = shape(x, f), shape(x * 1.1, f)
    spec = MetricSpec.parse({"lengthscale": 0.5, "precision": "single"})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kernel = device.kernel(a.kernel)
    sets, memos = [a.elements.fields, b.elements.fields], [a.elements.memo, b.elements.memo]
    kept = device.pack(sets, kernel, memos)
    assert device.pack(sets, kernel, memos) is kept  # the layouts' memo and the device's packs
    fresh = device.pack(sets, kernel)  # laid out again, not kept
    assert fresh is not kept and device.pack(sets, kernel) is not fresh
    pairs = np.array([(0, 1), (1, 0), (0, 0)])
    one, other = device.pair_sums(kernel, kept, pairs, True), device.pair_sums(kernel, fresh, pairs, True)
    assert np.array_equal(one.values, other.values) and all(map(np.array_equal, one.grads, other.grads))
    # another lengthscale's unit: another layout, another pack; the device keeps a few
    wide = device.kernel(plan(MetricSpec.parse({"lengthscale": 3.0, "precision": "single"}), S).terms[0].kernel)
    assert device.pack(sets, wide, memos) is not kept
    for n in range(device_module.PACKS_KEPT + 1):
        extra = shape(x * (1.2 + n / 10), f)
        e = plan(spec, extra).terms[0].elements
        device.pack([e.fields, b.elements.fields], kernel, [e.memo, b.elements.memo])
    assert len(device._packs) <= device_module.PACKS_KEPT
    assert device.pack(sets, kernel, memos) is not kept  # pushed out by the later ones


def test_a_distances_launch_is_kept_with_its_pack_and_gives_the_bits_of_a_fresh_one(device, monkeypatch):
    import numpy as np

    from service.compute import device as device_module
    from service.domain.metrics import plan

    x, f = icosphere(2)
    S, T = shape(x, f), shape(x * 1.1 + 0.05, f)
    spec = MetricSpec.parse({"lengthscale": 0.5, "precision": "single"})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kernel = device.kernel(a.kernel)
    sets = [a.elements.fields, b.elements.fields]
    packed = device.pack(sets, kernel)
    pairs, graded = np.array([(0, 1), (1, 1), (0, 0)]), np.array([True, False, True])
    first = device.pair_sums(kernel, packed, pairs, graded)
    assert len(packed.launches) == 1
    calls = []
    from service.compute import plans as plans_module

    original = plans_module.exact_units

    def counted(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(plans_module, "exact_units", counted)
    again = device.pair_sums(kernel, packed, pairs, graded)
    assert calls == []  # the kept work list, not laid out again
    # a new pack of sets of the same counts (an optimiser's source, moved): its launch is
    # new, its work list the one kept by the counts (plans.ExactPlans)
    moved = [sets[0] * 1.01, sets[1]]
    fresh = device.pair_sums(kernel, device.pack(sets, kernel), pairs, graded)
    shifted = device.pair_sums(kernel, device.pack(moved, kernel), pairs, graded)
    assert calls == []
    device.exact_plans = plans_module.ExactPlans()  # none kept: laid out again, the same bits
    unkept = device.pair_sums(kernel, device.pack(sets, kernel), pairs, graded)
    assert calls == [1]
    for one in (again, fresh, unkept):
        assert np.array_equal(one.values, first.values) and np.array_equal(one.bounds, first.bounds)
        assert one.grads[1] is None and all(np.array_equal(g, h) for g, h in zip(one.grads[::2], first.grads[::2]))
    assert not np.array_equal(shifted.values, first.values)
    # other pairs, or the same pairs with other gradients, are other launches; a few kept
    for k in range(device_module.LAUNCHES_KEPT + 1):
        device.pair_sums(kernel, packed, pairs[: 1 + k % 3], [bool(k & 4)] * (1 + k % 3))
    assert 1 < len(packed.launches) <= device_module.LAUNCHES_KEPT
    # truncated sums depend on their budgets: laid out every time, never kept
    before = dict(packed.launches)
    device.pair_sums(kernel, packed, pairs, graded, budgets=np.full(3, 1e-3))
    assert packed.launches == before
    # nor are the launches of a pack larger than the device keeps (their buffers are large)
    monkeypatch.setattr(device_module, "PACKS_KEPT_MAX", packed.stride - 1)
    large = device.pack(sets, kernel)
    again = device.pair_sums(kernel, large, pairs, graded)
    assert large.launches == {} and np.array_equal(again.values, first.values)


def test_the_kept_work_lists_stay_within_their_count_and_bytes(device):
    import numpy as np

    from service.compute.plans import ExactPlans
    from service.domain.metrics import plan

    spec = MetricSpec.parse({"lengthscale": 0.5, "precision": "single"})
    kernel = None
    sets = []
    for sub in (1, 2, 3):
        x, f = icosphere(sub)
        term = plan(spec, shape(x, f)).terms[0]
        kernel = device.kernel(term.kernel)
        sets.append(term.elements.fields)
    packed = device.pack(sets, kernel)
    lists = {}
    for pairs in ([(0, 0)], [(1, 1)], [(2, 2)], [(0, 2), (2, 0)]):
        pairs = np.array(pairs)
        graded = np.ones(len(pairs), bool)
        lists[pairs.tobytes()] = ExactPlans().get(packed, pairs, graded, True, device.units_wanted)
    sizes = {k: sum(a.nbytes for a in v if a is not None) for k, v in lists.items()}
    budget = 8 * max(sizes.values())  # every list small enough to be kept
    cache = ExactPlans(kept=3, budget=budget)
    for k in lists:
        got = cache.get(
            packed, np.frombuffer(k, np.int64).reshape(-1, 2), np.ones(len(k) // 16, bool), True, device.units_wanted
        )
        assert all(a is None or not a.flags.writeable for a in got)  # shared: read-only
        assert len(cache._plans) <= 3 and cache._bytes <= budget
    assert cache._bytes == sum(sum(a.nbytes for a in v if a is not None) for v in cache._plans.values())
    small = ExactPlans(budget=8 * min(sizes.values()) - 8)  # the smallest list is above an eighth
    for k in lists:
        small.get(
            packed, np.frombuffer(k, np.int64).reshape(-1, 2), np.ones(len(k) // 16, bool), True, device.units_wanted
        )
    assert small._plans == {} and small._bytes == 0


def test_launches_in_turn_on_one_built_kernel_each_get_their_own_arguments(device):
    import numpy as np

    from service.domain.metrics import plan

    x, f = icosphere(2)
    S, T = shape(x, f), shape(x * 1.1 + 0.05, f)
    # two lengthscales with the same layout unit: one pack, one program, two coefficient buffers
    specs = [MetricSpec.parse({"lengthscale": l, "precision": "single"}) for l in (0.5, 0.6)]
    kernels = [device.kernel(plan(s, S).terms[0].kernel) for s in specs]
    assert kernels[0].layout_key == kernels[1].layout_key and kernels[0] != kernels[1]
    a, b = plan(specs[0], S).terms[0], plan(specs[0], T).terms[0]
    packed = device.pack([a.elements.fields, b.elements.fields], kernels[0])
    calls = [
        (kernels[0], [(0, 1)], False),
        (kernels[0], [(1, 0)], False),
        (kernels[1], [(0, 1)], False),
        (kernels[0], [(0, 1)], True),
    ]
    first = [device.pair_sums(k, packed, np.array(p), g) for k, p, g in calls]
    for _ in range(2):  # in turn, each launch kept: the arguments move between them
        for (k, p, g), want in zip(calls, first):
            got = device.pair_sums(k, packed, np.array(p), g)
            assert np.array_equal(got.values, want.values) and np.array_equal(got.bounds, want.bounds)
    assert first[0].values[0] != first[1].values[0] and first[0].values[0] != first[2].values[0]
    fresh = device.pack([a.elements.fields, b.elements.fields], kernels[0])
    for (k, p, g), want in zip(calls, first):
        assert np.array_equal(device.pair_sums(k, fresh, np.array(p), g).values, want.values)


def test_a_kept_launch_called_from_threads_at_once_gives_every_caller_its_own_bits(device):
    # each kept launch lends its host output array to one call at a time: callers that
    # overlap (a server's request and a job), on one launch or on two, each read their own
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from service.domain.metrics import plan

    x, f = icosphere(3)
    S, T = shape(x, f), shape(x * 1.1 + 0.05, f)
    spec = MetricSpec.parse({"lengthscale": 0.5, "precision": "single"})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kernel = device.kernel(a.kernel)
    packed = device.pack([a.elements.fields, b.elements.fields], kernel)
    calls = [(np.array([(0, 1), (0, 0), (1, 1)]), np.array([True, True, False])), (np.array([(1, 0)]), False)]
    want = [device.pair_sums(kernel, packed, p, g) for p, g in calls]
    assert len(packed.launches) == 2

    def run(k):
        p, g = calls[k % 2]
        return k % 2, device.pair_sums(kernel, packed, p, g)

    with ThreadPoolExecutor(4) as pool:
        for k, got in pool.map(run, range(40)):
            assert np.array_equal(got.values, want[k].values) and np.array_equal(got.bounds, want[k].bounds)
            if k == 0:
                assert all(np.array_equal(g, h) for g, h in zip(got.grads[:2], want[0].grads[:2]))
