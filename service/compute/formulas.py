"""The point kernels and pairings of ``kernels/pairsum.h``, one row of facts each.

The kernel sums ``k(p_i, q_j) pair(a_i, b_j)``; which ``k`` and which ``pair`` are build
defines (``POINT_KERNEL``, ``PAIRING``) whose codes are generated from these tables
(``codes``), so a pairing is added here, beside its branch of ``pairing()`` in the header,
and nowhere else. A pairing's row holds what the host needs to scale, bound and take apart
its attributes (``adim`` numbers an element, given as (adim, n) arrays):

- ``groups``: attribute slices scaled apart by powers of two (the pairing is homogeneous
  in each, so the scales factor out of the sum);
- ``magnitude``: (n,) m_i with |pair(a_i, b_j)| <= m_i m_j;
- ``parts``: attribute slices whose gradients are bounded apart (those the chain rule to
  the vertices takes apart), each with its group (None: not scaled);
- ``coefficients``: (len(parts), n) c_i with |d pair(a_i, b_j) / d a_i[part]| <= c_i m_j;
- ``rounding``: units of roundoff in one pairing, relative to m_i m_j (the casts included).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class PointKernel:
    """k(p, q) of squared distance r2 = |p - q|^2 / l^2 (several l: a sum of kernels)."""

    name: str
    code: int
    coefficient: float  # the kernel reads c r2 with c = coefficient / l^2


@dataclasses.dataclass(frozen=True)
class ExpError:
    """What one exp costs a pairing that takes one (``PairKernel.exp_rounding`` and
    ``exp_argument``): units of roundoff in its value and added to its argument."""

    value: float
    argument: float


@dataclasses.dataclass(frozen=True)
class Pairing:
    """pair(a, b) of two elements' attributes; see the module's docstring for each field."""

    name: str
    code: int
    groups: Callable[[int], list[slice]]
    magnitude: Callable[[np.ndarray], np.ndarray]
    parts: Callable[[int], list[tuple[slice, int | None]]]
    coefficients: Callable[[np.ndarray, float], np.ndarray]
    rounding: Callable[[int, float, ExpError], float]


def _norm(a: np.ndarray) -> np.ndarray:
    return np.asarray(np.sqrt((a * a).sum(axis=0)))


def _halves_norms(a: np.ndarray) -> np.ndarray:
    h = a.shape[0] // 2
    return np.asarray(np.sqrt((a[:h] ** 2).sum(axis=0)) * np.sqrt((a[h:] ** 2).sum(axis=0)))


def _dotdot_coefficients(a: np.ndarray, param: float) -> np.ndarray:
    # d/dt_i = t_j <N_i, N_j>, d/dN_i = N_j <t_i, t_j>: each bounded by m_j times the other half's norm
    h = a.shape[0] // 2
    return np.stack([np.sqrt((a[h:] ** 2).sum(axis=0)), np.sqrt((a[:h] ** 2).sum(axis=0))])


def _varifold_coefficients(slope: Callable[[float], float]) -> Callable[[np.ndarray, float], np.ndarray]:
    # (w_i w_j g'(s) u_j, w_j g(s)) with |s| <= 1 and g' <= slope(param)
    def coefficients(a: np.ndarray, param: float) -> np.ndarray:
        return np.stack([slope(param) * np.abs(a[-1]), np.ones(a.shape[1])]) * (1.0 + 1e-12)

    return coefficients


def _varifold_groups(adim: int) -> list[slice]:
    return [slice(adim - 1, adim)]  # the weight; the unit vector stays as it is


def _varifold_parts(adim: int) -> list[tuple[slice, int | None]]:
    return [(slice(0, adim - 1), None), (slice(adim - 1, adim), 0)]


def _varifold_magnitude(a: np.ndarray) -> np.ndarray:
    return np.asarray(np.abs(a[-1]))


POINT_KERNELS: dict[str, PointKernel] = {
    k.name: k
    for k in (
        PointKernel("gaussian", 1, 0.5),  # exp(-r2 / 2)
        PointKernel("cauchy", 2, 1.0),  # 1 / (1 + r2)
    )
}

PAIRINGS: dict[str, Pairing] = {
    p.name: p
    for p in (
        # <a, b>: currents, curves' normal cycles, surfaces' boundary terms
        Pairing(
            "dot",
            1,
            groups=lambda adim: [slice(0, adim)],
            magnitude=_norm,
            parts=lambda adim: [(slice(0, adim), 0)],
            coefficients=lambda a, param: np.ones((1, a.shape[1])),  # d/da_i = b_j
            rounding=lambda adim, param, exp: adim + 2,
        ),
        # w w' <u, u'>^2, a = (u, w)
        Pairing(
            "varifold_unoriented",
            2,
            groups=_varifold_groups,
            magnitude=_varifold_magnitude,
            parts=_varifold_parts,
            coefficients=_varifold_coefficients(lambda param: 2.0),
            rounding=lambda adim, param, exp: 2 * (adim + 1) + 4,
        ),
        # w w' exp(param (<u, u'> - 1)): param times the error of s, the argument's own, exp, products
        Pairing(
            "varifold_oriented",
            3,
            groups=_varifold_groups,
            magnitude=_varifold_magnitude,
            parts=_varifold_parts,
            coefficients=_varifold_coefficients(lambda param: param),
            rounding=lambda adim, param, exp: param * (adim + 1 + 2 * exp.argument) + exp.value + 3,
        ),
        # <t, t'> <N, N'>, a = (t, N): surfaces' normal cycles on their edges
        Pairing(
            "dotdot",
            4,
            groups=lambda adim: [slice(0, adim // 2), slice(adim // 2, adim)],
            magnitude=_halves_norms,
            parts=lambda adim: [(slice(0, adim // 2), 0), (slice(adim // 2, adim), 1)],
            coefficients=_dotdot_coefficients,
            rounding=lambda adim, param, exp: 2 * (adim // 2 + 2) + 1,
        ),
    )
}


def codes() -> dict[str, int]:
    """The header's names for the codes: ``KERNEL_GAUSSIAN``, ..., ``PAIRING_DOT``, ..."""
    out = {f"KERNEL_{k.name.upper()}": k.code for k in POINT_KERNELS.values()}
    out.update({f"PAIRING_{p.name.upper()}": p.code for p in PAIRINGS.values()})
    return out
