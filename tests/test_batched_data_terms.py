"""The data terms of a batch of registrations (engine.source_distances): every pair's d^2,
bound, gradient and self-terms are squared_distance's with ``source_first``, to the bit,
whatever else is in the batch; under every metric family, precision auto (single, then double for the pairs that
need it), with targets' self-terms known or summed, a pair of one geometry, and a
truncated metric (summed pair by pair)."""

import numpy as np
import pytest

from service.compute.engine import source_distances, squared_distance
from service.domain.metrics import bind
from service.domain.shapes import from_arrays

from factories import deform, ellipse, helix, icosphere

SURFACE_METRICS = [
    {"metric": "currents", "lengthscale": 0.4},
    {"metric": "currents", "lengthscale": 0.4, "precision": "double"},
    {"metric": "varifold", "lengthscale": 0.5, "orientation": "unoriented"},
    {"metric": "varifold", "lengthscale": 0.5, "orientation": "oriented", "precision": "single"},
    {"metric": "normal_cycles", "lengthscale": 0.5},
    {"metric": "currents", "lengthscale": 0.4, "tolerance": 1e-6},
]


def _same(a, b):
    assert a.squared_distance == b.squared_distance
    assert a.error_bound == b.error_bound
    assert a.precision_used == b.precision_used
    assert np.array_equal(a.source_gradient, b.source_gradient)
    assert a.target_gradient is None


def _surfaces():
    x, f = icosphere(2)
    sources = [from_arrays(deform(x, 0.1, seed=s), faces=f) for s in range(3)]
    targets = [from_arrays(deform(x, 0.15, seed=10 + s), faces=f) for s in range(3)]
    y, g = icosphere(1)
    sources.append(from_arrays(1.1 * y, faces=g))  # another size of mesh in the same batch
    targets.append(from_arrays(deform(x, 0.1, seed=20), faces=f))
    sources.append(targets[0])  # a pair of one geometry: d^2 is 0 to the bit
    targets.append(targets[0])
    return list(zip(sources, targets))


@pytest.mark.parametrize("metric", SURFACE_METRICS, ids=lambda m: "-".join(str(v) for v in m.values()))
def test_a_batch_of_surface_pairs_gives_each_pair_its_own_bits(device, metric):
    pairs = _surfaces()
    bound = bind(metric, *pairs[0])
    batch = source_distances(pairs, bound, device)
    assert len(batch) == len(pairs)
    for (s, t), got in zip(pairs, batch):
        _same(got, squared_distance(s, t, bound, "source", device, source_first=True))
    assert batch[-1].squared_distance == 0.0
    # the targets' self-terms the batch summed, given back: the same bits again, none summed
    known = [r.self_terms_by_precision for r in batch]
    again = source_distances(pairs, bound, device, [{p: t[1] for p, t in k.items()} for k in known])
    for first, second in zip(batch, again):
        _same(first, second)


def test_auto_sends_only_the_pairs_that_need_it_to_double(device):
    """Precision auto: a pair whose single bound misses (unit spheres at a lengthscale of
    100: their d^2 cancels) goes to double, the others stay in single, as each would alone."""
    x, f = icosphere(2)
    small = (from_arrays(x, faces=f), from_arrays(deform(x, 0.1, seed=2), faces=f))
    large = (from_arrays(300 * x, faces=f), from_arrays(300 * deform(x, 0.1, seed=2), faces=f))
    bound = bind({"lengthscale": 100.0}, *small)
    got = source_distances([large, small, large], bound, device)
    alone = [squared_distance(s, t, bound, "source", device, source_first=True) for s, t in (large, small, large)]
    assert [r.precision_used for r in got] == [r.precision_used for r in alone] == ["single", "double", "single"]
    for a, b in zip(got, alone):
        _same(a, b)


def test_a_batch_single_cannot_hold_is_summed_pair_by_pair(device):
    x, e = ellipse(30)
    pairs = [(from_arrays(x, edges=e), from_arrays(deform(x, 0.2, seed=s), edges=e)) for s in range(2)]
    bound = bind({"lengthscale": 1e-18}, *pairs[0])
    for (s, t), got in zip(pairs, source_distances(pairs, bound, device)):
        assert got.precision_used == "double"
        _same(got, squared_distance(s, t, bound, "source", device, source_first=True))


def test_curves_in_3d_batch_too(device):
    x, e = helix(60)
    pairs = [
        (from_arrays(deform(x, 0.05, seed=s), edges=e), from_arrays(deform(x, 0.1, seed=9), edges=e)) for s in range(4)
    ]
    for metric in ({"metric": "currents", "lengthscale": 0.5}, {"metric": "normal_cycles", "lengthscale": 0.5}):
        bound = bind(metric, *pairs[0])
        for (s, t), got in zip(pairs, source_distances(pairs, bound, device)):
            _same(got, squared_distance(s, t, bound, "source", device, source_first=True))


@pytest.mark.parametrize("metric", SURFACE_METRICS[:5], ids=lambda m: "-".join(str(v) for v in m.values()))
def test_source_first_sums_the_cross_term_once_within_the_bound_of_the_canonical_one(device, metric, monkeypatch):
    """squared_distance(source_first=True) takes <S, T> from the sum S's gradient needs: the
    gradient the canonical call's bits, d^2 within the two calls' error bounds, and one
    cross sum in the launch where the canonical orientation (the smaller content id the
    source) would add <T, S> beside it."""
    from service.compute.device import Device

    launched = []
    real = Device.pair_sums

    def spy(self, kernel, packed, pairs, *args, **kwargs):
        launched.append(sorted(map(tuple, np.asarray(pairs).tolist())))
        return real(self, kernel, packed, pairs, *args, **kwargs)

    monkeypatch.setattr(Device, "pair_sums", spy)
    flipped = 0
    for s, t in _surfaces()[:4]:
        bound = bind(metric, s, t)
        launched.clear()
        canonical = squared_distance(s, t, bound, "source", device)
        crosses = [p for p in launched[0] if p[0] != p[1]]
        launched.clear()
        fast = squared_distance(s, t, bound, "source", device, source_first=True)
        assert [p for p in launched[0] if p[0] != p[1]] == [(0, 1)]
        flipped += crosses == [(0, 1), (1, 0)]
        assert crosses in ([(0, 1)], [(0, 1), (1, 0)])
        assert (crosses == [(0, 1)]) == (s.content_hash() < t.content_hash())
        assert np.array_equal(fast.source_gradient, canonical.source_gradient)
        for p, terms in canonical.self_terms_by_precision.items():
            assert [x.energy for x in fast.self_terms_by_precision[p]] == [x.energy for x in terms]
        assert abs(fast.squared_distance - canonical.squared_distance) <= fast.error_bound + canonical.error_bound
        assert fast.precision_used == canonical.precision_used
    assert 0 < flipped < 4  # both orientations met
