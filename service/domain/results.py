"""Labelled distance matrices and the files they are written as: JSON, .npy, .npz, CSV.

One ``LabelledMatrix`` serves the HTTP results and the CLI's outputs, so that both write
the same files. Missing entries of a partial result are NaN in arrays and null in JSON.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import zipfile
from collections.abc import Iterator
from typing import Any, Literal, get_args

import numpy as np

ResultFormat = Literal["json", "npy", "npz", "csv"]
RESULT_FORMATS: tuple[str, ...] = get_args(ResultFormat)
MEDIA_TYPES = {
    "json": "application/json",
    "npy": "application/octet-stream",
    "npz": "application/octet-stream",
    "csv": "text/csv; charset=utf-8",
}


def label(names: list[str], fallback: str) -> str:
    """One text label for a row: its names joined by ' | ' (a shape uploaded under several
    names holds all of them), or ``fallback`` (the id) when it has none."""
    return " | ".join(names) if names else fallback


@dataclasses.dataclass
class LabelledMatrix:
    """squared_distances (r, c) float64 and their error bounds (r, c), with the ids and
    labels of its rows and columns; the ``method`` that computed it ("exact" or
    "spectral") and, spectral, the NUFFT's ``error_estimates`` (r, c) beside the bounds."""

    squared_distances: np.ndarray
    error_bounds: np.ndarray
    rows: list[str]
    columns: list[str]
    row_labels: list[str]
    column_labels: list[str]
    metric: dict[str, Any]
    partial: bool = False
    method: str = "exact"
    error_estimates: np.ndarray | None = None

    @property
    def distances(self) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.asarray(np.sqrt(np.maximum(self.squared_distances, 0.0)))

    def to_pandas(self) -> Any:
        """The squared distances as a DataFrame indexed by the row and column labels."""
        import pandas as pd

        return pd.DataFrame(self.squared_distances, index=self.row_labels, columns=self.column_labels)

    def to_json(self) -> dict[str, Any]:
        """The JSON result as a dict (small matrices; ``stream("json")`` writes the same text
        a row at a time)."""
        out: dict[str, Any] = json.loads(b"".join(self.stream("json")))
        return out

    def stream(self, fmt: str, rows_a_chunk: int = 64) -> Iterator[bytes]:
        """The bytes of the result in ``fmt`` (one of ``RESULT_FORMATS``), a few rows at a
        time: an answer never holds more of its text than ``rows_a_chunk`` rows."""
        return {"json": self._json, "npy": self._npy, "npz": self._npz, "csv": self._csv}[fmt](rows_a_chunk)

    def encode(self, fmt: str) -> bytes:
        """The bytes of the result in ``fmt``, whole (the CLI's files)."""
        return b"".join(self.stream(fmt))

    def _json(self, chunk: int) -> Iterator[bytes]:
        head = {
            "rows": self.rows,
            "columns": self.columns,
            "row_labels": self.row_labels,
            "column_labels": self.column_labels,
        }
        yield json.dumps(head)[:-1].encode()
        arrays: list[tuple[str, np.ndarray | None]] = [
            ("squared_distances", self.squared_distances),
            ("error_bounds", self.error_bounds),
            ("distances", None),
        ]
        if self.error_estimates is not None:
            arrays.append(("error_estimates", self.error_estimates))
        for key, a in arrays:
            yield f', "{key}": ['.encode()
            for i in range(0, self.squared_distances.shape[0], chunk):
                block = self.distances_of(i, i + chunk) if a is None else a[i : i + chunk]
                text = ", ".join(json.dumps([None if math.isnan(x) else x for x in row]) for row in block.tolist())
                yield ((", " if i else "") + text).encode()
            yield b"]"
        tail = ', "error_estimates": null' if self.error_estimates is None else ""
        tail += f', "metric": {json.dumps(self.metric)}, "method": {json.dumps(self.method)}'
        yield (tail + f', "partial": {json.dumps(self.partial)}}}').encode()

    def distances_of(self, start: int, stop: int) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.asarray(np.sqrt(np.maximum(self.squared_distances[start:stop], 0.0)))

    def _npy(self, chunk: int) -> Iterator[bytes]:
        yield from _npy_member(self.squared_distances, chunk)

    def _npz(self, chunk: int) -> Iterator[bytes]:
        """squared_distances, error_bounds, rows, columns (ids), row_labels, column_labels:
        plain arrays, readable with ``np.load(..., allow_pickle=False)``; a zip written as
        it streams (sizes after each member, ZIP64)."""
        sink = _Sink()
        members = [
            ("squared_distances", self.squared_distances),
            ("error_bounds", self.error_bounds),
            *([] if self.error_estimates is None else [("error_estimates", self.error_estimates)]),
            ("rows", np.array(self.rows, dtype=str)),
            ("columns", np.array(self.columns, dtype=str)),
            ("row_labels", np.array(self.row_labels, dtype=str)),
            ("column_labels", np.array(self.column_labels, dtype=str)),
        ]
        with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, a in members:
                with zf.open(name + ".npy", "w", force_zip64=True) as member:
                    for part in _npy_member(a, chunk):
                        member.write(part)
                        yield sink.drain()
        yield sink.drain()

    def _csv(self, chunk: int) -> Iterator[bytes]:
        """A header row (``label`` then the column labels) and one row per matrix row: its
        label, then the squared distances (empty where missing). Labels that a spreadsheet
        would take for a formula start with a quote."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["label", *map(spreadsheet_text, self.column_labels)])
        for i in range(0, self.squared_distances.shape[0], chunk):
            for lab, row in zip(self.row_labels[i : i + chunk], self.squared_distances[i : i + chunk].tolist()):
                w.writerow([spreadsheet_text(lab), *("" if math.isnan(x) else repr(x) for x in row)])
            yield buf.getvalue().encode()
            buf.seek(0)
            buf.truncate()
        yield buf.getvalue().encode()


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_text(text: str) -> str:
    """A text cell that a spreadsheet reads as text: one starting like a formula (OWASP's
    characters) gets a leading quote, the rest is as it is."""
    return "'" + text if text.startswith(FORMULA_STARTS) else text


class _Sink(io.RawIOBase):
    """A write-only stream whose bytes are taken out as they come (a zip written while it
    is sent)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._told = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        self._parts.append(bytes(b))
        self._told += len(b)
        return len(b)

    def tell(self) -> int:
        return self._told

    def drain(self) -> bytes:
        out = b"".join(self._parts)
        self._parts.clear()
        return out


def _npy_member(a: np.ndarray, chunk: int) -> Iterator[bytes]:
    """``a`` as .npy bytes: the header, then ``chunk`` rows at a time (strings whole)."""
    a = np.ascontiguousarray(a)
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, np.lib.format.header_data_from_array_1_0(a))
    yield head.getvalue()
    if a.ndim < 2:
        yield a.tobytes()
        return
    for i in range(0, a.shape[0], chunk):
        yield a[i : i + chunk].tobytes()
