"""The cache of spectral coefficients (``SpectrumRecords``): each shape's ``Spectrum`` under a
metric, on one grid at a time (``spectral.Grid.key``)."""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence

from ..compute.spectral import Spectrum
from .codecs import _array, _blob, _keep_cached


class SpectrumRecords:
    """Cached spectra (mixed into ``Store``). A shape keeps one grid's coefficients a metric:
    keeping another grid's replaces them (a database that outgrew its grid's period does not
    come back to it), so what is read is always of the grid asked for."""

    def _conn(self) -> sqlite3.Connection:  # pragma: no cover - Store's
        raise NotImplementedError

    def get_spectra(self, sids: Sequence[str], metric: str, grid: str) -> dict[str, Spectrum]:
        """The kept spectra of those of ``sids`` that have one under ``metric`` on ``grid``."""
        out: dict[str, Spectrum] = {}
        conn = self._conn()
        for sid in sids:
            row = conn.execute(
                "SELECT vector, mass, norm, weighted, energy FROM spectra"
                " WHERE shape_id = ? AND metric = ? AND grid = ?",
                (sid, metric, grid),
            ).fetchone()
            if row is not None:
                out[sid] = Spectrum(_array(row["vector"]), row["mass"], row["norm"], row["weighted"], row["energy"])
        return out

    def spectra_kept(self, sids: Sequence[str], metric: str, grid: str) -> set[str]:
        """Those of ``sids`` that have a kept spectrum under ``metric`` on ``grid``."""
        conn = self._conn()
        return {
            sid
            for sid in sids
            if conn.execute(
                "SELECT 1 FROM spectra WHERE shape_id = ? AND metric = ? AND grid = ?", (sid, metric, grid)
            ).fetchone()
        }

    def spectrum_steps(self, sids: Sequence[str], metric: str) -> dict[str, int]:
        """The period's step (``Grid.step``) of the grid each of ``sids`` keeps a spectrum
        on under ``metric``, for those that keep one."""
        conn = self._conn()
        out = {}
        for sid in sids:
            row = conn.execute("SELECT step FROM spectra WHERE shape_id = ? AND metric = ?", (sid, metric)).fetchone()
            if row is not None:
                out[sid] = int(row["step"])
        return out

    def put_spectrum(self, sid: str, metric: str, grid: str, step: int, spectrum: Spectrum) -> None:
        """Keep a shape's spectrum on ``grid`` (of the period's ``step``), in place of any other
        grid's under ``metric``."""
        _keep_cached(
            self._conn(),
            "INSERT OR REPLACE INTO spectra (shape_id, metric, grid, step, vector, mass, norm, weighted, energy)"
            " VALUES (?,?,?,?,?,?,?,?,?)",
            (
                sid,
                metric,
                grid,
                step,
                _blob(spectrum.vector),
                spectrum.mass,
                spectrum.norm,
                spectrum.weighted,
                spectrum.energy,
            ),
            "a shape's spectrum",
        )

    def count_spectra(self, sid: str | None = None) -> int:
        if sid is None:
            return self._conn().execute("SELECT COUNT(*) FROM spectra").fetchone()[0]
        return self._conn().execute("SELECT COUNT(*) FROM spectra WHERE shape_id = ?", (sid,)).fetchone()[0]
