"""The table of pairings and point kernels (service/compute/formulas.py) against the kernel
header it generates codes for, and each row's facts against the pairing they describe."""

import re

import numpy as np
import pytest

from service.compute.formulas import PAIRINGS, POINT_KERNELS, codes
from service.compute.platforms import kernel_dir


def test_every_row_has_its_branch_in_the_header_and_every_branch_its_row():
    header = (kernel_dir() / "pairsum.h").read_text()
    used = set(re.findall(r"PAIRING == PAIRING_(\w+)", header))
    assert used == {name.upper() for name in PAIRINGS}
    assert set(re.findall(r"POINT_KERNEL == KERNEL_(\w+)", header)) == {name.upper() for name in POINT_KERNELS}
    assert not re.search(r"#define (PAIRING|KERNEL)_[A-Z]", header)  # the codes come from the table alone
    assert {f"PAIRING_{n.upper()}" for n in PAIRINGS} | {f"KERNEL_{n.upper()}" for n in POINT_KERNELS} == set(codes())
    assert len({p.code for p in PAIRINGS.values()}) == len(PAIRINGS)
    assert len({k.code for k in POINT_KERNELS.values()}) == len(POINT_KERNELS)


def _pair(name: str, a: np.ndarray, b: np.ndarray, param: float) -> float:
    """pair(a, b) in float64, written from the header's comment (not from the table)."""
    if name == "dot":
        return float(a @ b)
    if name == "dotdot":
        h = len(a) // 2
        return float((a[:h] @ b[:h]) * (a[h:] @ b[h:]))
    s = a[:-1] @ b[:-1]
    g = s * s if name == "varifold_unoriented" else np.exp(param * (s - 1))
    return float(a[-1] * b[-1] * g)


def _attributes(name: str, adim: int, n: int, rng) -> np.ndarray:
    """(adim, n) attributes as the metrics make them: a varifold's unit vector and weight."""
    a = rng.normal(size=(adim, n))
    if name.startswith("varifold"):
        a[:-1] /= np.linalg.norm(a[:-1], axis=0)
        a[-1] = np.abs(a[-1])
    return a


@pytest.mark.parametrize("name", sorted(PAIRINGS))
def test_a_rows_magnitude_bounds_its_pairing_and_its_coefficients_bound_the_gradient(name):
    rng = np.random.default_rng(7)
    row, adim, param = PAIRINGS[name], (6 if name == "dotdot" else 4), 3.0
    a, b = _attributes(name, adim, 40, rng), _attributes(name, adim, 40, rng)
    ma, mb = row.magnitude(a), row.magnitude(b)
    ca = row.coefficients(a, param)
    parts = row.parts(adim)
    assert ca.shape == (len(parts), 40)
    covered = sorted(i for sl, _ in parts for i in range(adim)[sl])
    assert covered == list(range(adim))  # the parts take the attributes apart, each once
    h = 1e-6
    for i in range(40):
        for j in range(40):
            assert abs(_pair(name, a[:, i], b[:, j], param)) <= ma[i] * mb[j] * (1 + 1e-12)
            grad = np.empty(adim)
            for c in range(adim):  # central differences of the float64 pairing
                up, down = a[:, i].copy(), a[:, i].copy()
                up[c] += h
                down[c] -= h
                grad[c] = (_pair(name, up, b[:, j], param) - _pair(name, down, b[:, j], param)) / (2 * h)
            for p, (sl, _) in enumerate(parts):
                assert np.linalg.norm(grad[sl]) <= ca[p, i] * mb[j] * (1 + 1e-6) + 1e-9


@pytest.mark.parametrize("name", sorted(PAIRINGS))
def test_a_pairing_is_homogeneous_in_each_of_its_groups(name):
    """Scaling a group of a by s scales pair(a, b) by s: what lets a launch scale groups apart."""
    rng = np.random.default_rng(3)
    row, adim = PAIRINGS[name], (6 if name == "dotdot" else 4)
    a, b = _attributes(name, adim, 1, rng)[:, 0], _attributes(name, adim, 1, rng)[:, 0]
    for sl in row.groups(adim):
        scaled = a.copy()
        scaled[sl] *= 8.0
        assert _pair(name, scaled, b, 3.0) == pytest.approx(8.0 * _pair(name, a, b, 3.0), rel=1e-12)


def test_the_kernels_a_metric_may_name_are_the_tables():
    from service.domain.metric_schema import KERNELS

    assert set(KERNELS) == set(POINT_KERNELS)
