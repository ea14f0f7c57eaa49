"""The cache of self-terms <S,S> (and their gradients), keyed by shape and normalised
metric (``SelfTermRecords``)."""

from __future__ import annotations

import sqlite3

from ..domain.metrics import SelfTerm
from .codecs import _arrays, _blob_of_arrays, _keep_cached


class SelfTermRecords:
    """Cached self-terms (mixed into ``Store``): computed once per shape and metric."""

    def _conn(self) -> sqlite3.Connection:  # pragma: no cover - Store's
        raise NotImplementedError

    def get_self_term(self, sid: str, key: str, gradient: bool = True) -> SelfTerm | None:
        """The cached <S,S> of a shape under ``key``, with its gradient if one is kept and
        ``gradient`` asks for it (read only then: a large shape's is megabytes)."""
        row = (
            self._conn()
            .execute(
                f"SELECT energy, bound, {'gradient' if gradient else 'NULL AS gradient'}, gradient_bound"
                " FROM self_terms WHERE shape_id = ? AND metric = ?",
                (sid, key),
            )
            .fetchone()
        )
        if row is None:
            return None
        grads = None if row["gradient"] is None else _arrays(row["gradient"])
        return SelfTerm(row["energy"], None, row["bound"], row["gradient_bound"], element_gradients=grads)

    def get_self_terms(self, sids: list[str], keys: list[str], gradients=None) -> list[SelfTerm | None]:
        """The cached <S,S> of each shape under its key (``metrics.self_term_key``), with its
        gradient where ``gradients`` (one bool a shape; default: all) asks for it."""
        gradients = [True] * len(sids) if gradients is None else gradients
        return [self.get_self_term(sid, key, g) for sid, key, g in zip(sids, keys, gradients)]

    def keep_self_terms(self, sids: list[str], keys: list[str], known: list, used) -> None:
        """Store the self-terms of ``used`` that are not the ``known`` (cached) objects."""
        for sid, key, old, new in zip(sids, keys, known, used):
            if new is not old:
                self.put_self_term(sid, key, new)

    def put_self_term(self, sid: str, metric_key: str, term: SelfTerm) -> None:
        """Keep a self-term. A stored value is never replaced (every path computes the same
        bits, see ``compute.device``); a gradient computed later is added to it, with its bound."""
        grad = None if term.element_gradients is None else _blob_of_arrays(term.element_gradients)
        conn = self._conn()
        _keep_cached(
            conn,
            "INSERT INTO self_terms (shape_id, metric, energy, bound, gradient, gradient_bound)"
            " VALUES (?,?,?,?,?,?) ON CONFLICT (shape_id, metric) DO UPDATE SET"
            " gradient_bound = CASE WHEN self_terms.gradient IS NULL THEN excluded.gradient_bound"
            " ELSE self_terms.gradient_bound END,"
            " gradient = COALESCE(self_terms.gradient, excluded.gradient)",
            (sid, metric_key, term.energy, term.bound, grad, term.gradient_bound),
            "a self-term",
        )

    def count_self_terms(self, sid: str | None = None) -> int:
        if sid is None:
            return self._conn().execute("SELECT COUNT(*) FROM self_terms").fetchone()[0]
        return self._conn().execute("SELECT COUNT(*) FROM self_terms WHERE shape_id = ?", (sid,)).fetchone()[0]
