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

import numpy as np

RESULT_FORMATS = ("json", "npy", "npz", "csv")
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
    labels of its rows and columns."""

    squared_distances: np.ndarray
    error_bounds: np.ndarray
    rows: list[str]
    columns: list[str]
    row_labels: list[str]
    column_labels: list[str]
    metric: dict
    partial: bool = False

    @property
    def distances(self) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.sqrt(np.maximum(self.squared_distances, 0.0))

    def to_pandas(self):
        """The squared distances as a DataFrame indexed by the row and column labels."""
        import pandas as pd

        return pd.DataFrame(self.squared_distances, index=self.row_labels, columns=self.column_labels)

    def to_json(self) -> dict:
        def rows_of(a: np.ndarray):
            return [[None if math.isnan(x) else x for x in row] for row in a.tolist()]

        return {
            "rows": self.rows,
            "columns": self.columns,
            "row_labels": self.row_labels,
            "column_labels": self.column_labels,
            "squared_distances": rows_of(self.squared_distances),
            "error_bounds": rows_of(self.error_bounds),
            "distances": rows_of(self.distances),
            "metric": self.metric,
            "partial": self.partial,
        }

    def to_npy(self) -> bytes:
        buf = io.BytesIO()
        np.save(buf, self.squared_distances, allow_pickle=False)
        return buf.getvalue()

    def to_npz(self) -> bytes:
        """squared_distances, error_bounds, rows, columns (ids), row_labels, column_labels: plain arrays,
        readable with ``np.load(..., allow_pickle=False)``."""
        buf = io.BytesIO()
        np.savez(
            buf,
            squared_distances=self.squared_distances,
            error_bounds=self.error_bounds,
            rows=np.array(self.rows, dtype=str),
            columns=np.array(self.columns, dtype=str),
            row_labels=np.array(self.row_labels, dtype=str),
            column_labels=np.array(self.column_labels, dtype=str),
        )
        return buf.getvalue()

    def to_csv(self) -> bytes:
        """A header row (``label`` then the column labels) and one row per matrix row: its
        label, then the squared distances (empty where missing)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["label", *self.column_labels])
        for lab, row in zip(self.row_labels, self.squared_distances.tolist()):
            w.writerow([lab, *("" if math.isnan(x) else repr(x) for x in row)])
        return buf.getvalue().encode()

    def encode(self, fmt: str) -> bytes:
        """The bytes of the result in ``fmt`` (one of ``RESULT_FORMATS``)."""
        if fmt == "json":
            return json.dumps(self.to_json()).encode()
        return {"npy": self.to_npy, "npz": self.to_npz, "csv": self.to_csv}[fmt]()
