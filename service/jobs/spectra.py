"""Shapes' spectral coefficients kept between requests (``spectral.SpectrumCache``): the
most recently used in memory, up to a byte budget (``CURRENTS_SPECTRA_MEMORY_MB``), all of
them in the store, so that a shape is transformed once whatever asks for it, and a query
among a database reads its coefficients from memory."""

from __future__ import annotations

import collections
import threading
from collections.abc import Sequence

from ..compute.spectral import Grid, Spectrum
from ..store.database import Store
from ..store.shapes import ID_LENGTH


class StoredSpectra:
    """``spectral.SpectrumCache`` over ``store`` with an LRU of ``memory_bytes`` in front, by
    (shape id, terms): like the store, one grid's spectrum a shape and metric. Safe from
    several threads. ``transformed`` counts the spectra kept since it was made (each one a
    shape transformed)."""

    def __init__(self, store: Store, memory_bytes: int):
        self.store, self.memory_bytes = store, memory_bytes
        # (shape id, terms) -> (grid key, step, spectrum)
        self._items: collections.OrderedDict[tuple[str, str], tuple[str, int, Spectrum]] = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.transformed = 0

    def _remember(self, key: tuple[str, str], grid: str, step: int, spectrum: Spectrum) -> None:
        size = spectrum.vector.nbytes
        with self._lock:
            old = self._items.pop(key, None)
            self._bytes -= 0 if old is None else old[2].vector.nbytes
            if size > self.memory_bytes:
                return
            self._items[key] = (grid, step, spectrum)
            self._bytes += size
            while self._bytes > self.memory_bytes:
                _, gone = self._items.popitem(last=False)
                self._bytes -= gone[2].vector.nbytes

    def _held(self, hashes: Sequence[str], terms: str) -> dict[str, tuple[str, int, Spectrum]]:
        with self._lock:
            out = {}
            for h in hashes:
                hit = self._items.get((h[:ID_LENGTH], terms))
                if hit is not None:
                    self._items.move_to_end((h[:ID_LENGTH], terms))
                    out[h] = hit
            return out

    def get(self, hashes: Sequence[str], terms: str, grid: str) -> dict[str, Spectrum]:
        out = {h: hit[2] for h, hit in self._held(hashes, terms).items() if hit[0] == grid}
        missing = {h[:ID_LENGTH]: h for h in hashes if h not in out}
        read = self.store.get_spectra(list(missing), terms, grid)
        if read:  # all on one grid, so on one step: looked up once
            first = next(iter(read))
            step = self.store.spectrum_steps([first], terms)[first]
            for sid, spectrum in read.items():
                self._remember((sid, terms), grid, step, spectrum)
                out[missing[sid]] = spectrum
        return out

    def keep(self, content_hash: str, terms: str, grid: Grid, spectrum: Spectrum) -> None:
        sid = content_hash[:ID_LENGTH]
        self._remember((sid, terms), grid.key, grid.step, spectrum)
        with self._lock:
            self.transformed += 1
        self.store.put_spectrum(sid, terms, grid.key, grid.step, spectrum)

    def which(self, hashes: Sequence[str], terms: str, grid: str) -> set[str]:
        held = {h for h, hit in self._held(hashes, terms).items() if hit[0] == grid}
        rest = {h[:ID_LENGTH]: h for h in hashes if h not in held}
        return held | {rest[sid] for sid in self.store.spectra_kept(list(rest), terms, grid)}

    def steps(self, hashes: Sequence[str], terms: str) -> dict[int, int]:
        held = self._held(hashes, terms)
        counts = collections.Counter(hit[1] for hit in held.values())
        rest = [h[:ID_LENGTH] for h in hashes if h not in held]
        counts.update(self.store.spectrum_steps(rest, terms).values())
        return dict(counts)

    def forget(self, sid: str) -> None:
        """Drop a deleted shape's spectra from memory (the store's went with the shape)."""
        with self._lock:
            for key in [k for k in self._items if k[0] == sid]:
                self._bytes -= self._items.pop(key)[2].vector.nbytes
