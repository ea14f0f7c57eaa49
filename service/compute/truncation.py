"""How a metric's ``tolerance`` t becomes budgets of truncated pair sums.

With t > 0 every sum may leave out pairs (``Device.pair_sums(budgets=...)``) as long as
|d^2 - d^2_exact| <= t (<S,S> + <T,T>) beyond float rounding. The budgets that guarantee
it: (t / 2) <S,S> for a self-term and (t / 4) (<S,S> + <T,T>) for a cross term, so that
(t/2) SS + (t/2) TT + 2 (t/4) (SS + TT) = t (SS + TT). The self-terms are not known before
they are computed: a first pass takes (t / 2) times their diagonal (the i = j terms,
n_scales sum_i m_i^2, which smooth shapes exceed), and is kept only if its budget is at most
(t / 2) (value - bound), a lower bound of <S,S>; otherwise a second pass uses that lower
bound, and a pair whose lower bound is not positive is summed whole. Cross terms take their
budgets from the self-terms' lower bounds. A budget of 0 means summed whole.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ..domain.metrics import Plan

if TYPE_CHECKING:
    from .device import Device


def diagonal(plan: Plan, device: Device) -> float:
    """n_scales sum_i m_i^2 over the plan's terms (|scale| times each): the i = j part of
    <S,S> in absolute value, m as ``device`` runs the term (``PairKernel.magnitude``)."""
    total = 0.0
    for term in plan.terms:
        m = device.kernel(term.kernel).magnitude(term.elements.fields[term.kernel.pdim :])
        total += abs(term.scale) * len(term.kernel.lengthscales) * float(m @ m)
    return total


def lower(value: float, bound: float) -> float:
    """The least the exact value can be (at least 0: a self-term is never negative)."""
    return max(value - bound, 0.0)


def cross_budget(tolerance: float, self_lower_a: float, self_lower_b: float) -> float:
    return 0.25 * tolerance * (self_lower_a + self_lower_b)


def term_budgets(plan: Plan, budgets: np.ndarray) -> list[np.ndarray]:
    """Per term of ``plan``, the budgets of its pair sums: a total budget shared equally by
    the terms, each weighted by its scale in the total."""
    n = len(plan.terms)
    return [np.asarray(budgets, float) / (n * abs(t.scale)) for t in plan.terms]


def verified_self_sums(
    run: Callable[[np.ndarray, np.ndarray], tuple[Any, Any, Any]],
    diagonals: Sequence[float] | np.ndarray,
    tolerance: float,
) -> tuple[np.ndarray, np.ndarray, list[Any] | None]:
    """Self-terms under ``tolerance``: ``run(budgets (j,), idx (j,)) -> (values, bounds, extras)``
    sums the self-pairs ``idx`` (of k) with those total budgets (0: whole). Returns the k
    values, bounds and extras (or None), each from the pass its pair was kept from."""
    k = len(diagonals)
    budgets = 0.5 * tolerance * np.asarray(diagonals, float)
    values, bounds, extra = run(budgets, np.arange(k))
    values, bounds = np.array(values, float), np.array(bounds, float)
    extra = list(extra) if extra is not None else None
    for attempt in range(2):
        low = np.maximum(values - bounds, 0.0)
        bad = budgets > 0.5 * tolerance * low
        if not bad.any():
            break
        idx = np.nonzero(bad)[0]
        # second pass: half the lower bound just found, so that it verifies; then whole
        budgets[idx] = 0.25 * tolerance * low[idx] if attempt == 0 else 0.0
        v, b, e = run(budgets[idx], idx)
        values[idx], bounds[idx] = v, b
        if extra is not None:
            for n, j in enumerate(idx):
                extra[j] = e[n]
    return values, bounds, extra
