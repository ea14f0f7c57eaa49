"""Where a matrix's tiles run: a ``TileBackend``; in this process (``InProcessTiles``, the
default) or on a Dask cluster (``cluster.DaskTiles``)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol

import numpy as np

from ..compute.matrix import MatrixComputation


class TileBackend(Protocol):
    """Where a matrix's tiles run. ``run`` yields (tile, cross terms) as tiles finish, and
    may yield (None, None) as a heartbeat so that the caller can look for a cancel."""

    def run(self, todo: list[int]) -> Iterator[tuple[int | None, np.ndarray | None]]: ...

    def close(self) -> None: ...


class InProcessTiles:
    """Tiles on this process's device, one after the other (the default backend)."""

    def __init__(self, comp: MatrixComputation):
        self.comp = comp

    def run(self, todo: list[int]) -> Iterator[tuple[int | None, np.ndarray | None]]:
        for t in todo:
            yield t, self.comp.run_tile(t)

    def close(self) -> None:
        pass
