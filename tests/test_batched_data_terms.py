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
    nudged = targets[2].vertices.copy()
    nudged[0, 0] = np.nextafter(nudged[0, 0], np.inf)
    sources.append(targets[2].moved(nudged))  # one bit from a target's content: another shape
    targets.append(targets[2])
    sources.append(targets[1].moved(targets[1].vertices.copy()))  # a target's content, moved: d^2 is 0 to the bit
    targets.append(targets[1])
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
    assert batch[-1].squared_distance == batch[-2].squared_distance == 0.0  # (the nudged one: _same above)
    # the targets' self-terms the batch summed, given back: the same bits again, none summed
    known = [r.self_terms_by_precision for r in batch]
    again = source_distances(pairs, bound, device, [{p: t[1] for p, t in k.items()} for k in known])
    for first, second in zip(batch, again):
        _same(first, second)


def test_auto_sends_only_the_pairs_that_need_it_to_double(device):
    """Precision auto on a registration's data terms: a pair whose single bound misses 1e-5 of
    <S,S> + <T,T> (unit spheres at a lengthscale of 100: their d^2 cancels), or of d^2
    itself (a sphere and a slight deformation of it: d^2 small against the self-terms, as
    an optimiser's shapes come to match), goes to double; one that meets both (two spheres
    apart) stays single; each as it would alone. /distances keeps the second in single: its
    promise is relative to the self-terms only."""
    from service.domain.metrics import AUTO_TOLERANCE

    x, f = icosphere(2)
    small = (from_arrays(x, faces=f), from_arrays(deform(x, 0.1, seed=2), faces=f))
    near = (from_arrays(300 * x, faces=f), from_arrays(300 * deform(x, 0.1, seed=2), faces=f))
    apart = (from_arrays(300 * x, faces=f), from_arrays(300 * x + [600.0, 0.0, 0.0], faces=f))
    bound = bind({"lengthscale": 100.0}, *small)
    got = source_distances([apart, small, near], bound, device)
    alone = [squared_distance(s, t, bound, "source", device, source_first=True) for s, t in (apart, small, near)]
    assert [r.precision_used for r in got] == [r.precision_used for r in alone] == ["single", "double", "double"]
    for a, b in zip(got, alone):
        _same(a, b)
    single = squared_distance(*near, bound.with_precision("single"), "source", device, source_first=True)
    ss, tt = (t.energy for t in single.self_terms_by_precision["single"])
    assert AUTO_TOLERANCE * single.squared_distance < single.error_bound <= AUTO_TOLERANCE * (ss + tt)
    assert squared_distance(*near, bound, "source", device).precision_used == "single"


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
    order = ["single", "double"]
    for s, t in _surfaces()[:4]:
        bound = bind(metric, s, t)
        launched.clear()
        fast = squared_distance(s, t, bound, "source", device, source_first=True)
        assert [p for p in launched[0] if p[0] != p[1]] == [(0, 1)]
        # auto: the source-first sum in double wherever the canonical one is, and maybe more
        # (its bound within 1e-5 of d^2 too: test_auto_sends_only_the_pairs_that_need_it_to_double)
        used = squared_distance(s, t, bound, "source", device).precision_used
        assert order.index(fast.precision_used) >= order.index(used)
        launched.clear()
        canonical = squared_distance(s, t, bound.with_precision(fast.precision_used), "source", device)
        crosses = [p for p in launched[0] if p[0] != p[1]]
        flipped += crosses == [(0, 1), (1, 0)]
        assert crosses in ([(0, 1)], [(0, 1), (1, 0)])
        assert (crosses == [(0, 1)]) == (s.content_hash() < t.content_hash())
        assert np.array_equal(fast.source_gradient, canonical.source_gradient)
        for p, terms in canonical.self_terms_by_precision.items():
            assert [x.energy for x in fast.self_terms_by_precision[p]] == [x.energy for x in terms]
        assert abs(fast.squared_distance - canonical.squared_distance) <= fast.error_bound + canonical.error_bound
    assert 0 < flipped < 4  # both orientations met


def test_same_content_is_the_content_hashs_equality():
    """Shape.same_content, which a source-first sum asks instead of hashing a moved source:
    true exactly where the content hashes are equal."""
    x, f = icosphere(1)
    a = from_arrays(x, faces=f)
    zero = x.copy()
    zero[zero == 0] = -0.0  # equal numbers, other bytes: another hash
    nudged = x.copy()
    nudged[3, 1] = np.nextafter(nudged[3, 1], 0)
    others = [
        a,
        a.moved(x.copy()),
        a.moved(nudged),
        a.moved(zero),
        a.moved(x[:, :2].copy()),
        from_arrays(x, faces=f[::-1].copy()),
        from_arrays(np.c_[x[:, :2], np.zeros(len(x))], faces=f),
        from_arrays(x, faces=f).moved(x, input_dim=2),
    ]
    assert (zero == 0).any()
    for b in others:
        assert a.same_content(b) == (a.content_hash() == b.content_hash()) == b.same_content(a)
    assert sum(a.same_content(b) for b in others) == 2
