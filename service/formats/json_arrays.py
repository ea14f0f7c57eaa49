"""JSON arrays: ``{"vertices": [[x, y, z], ...], "faces" | "edges": [[i, j, k], ...]}``,
parsed a little at a time (``jsontext``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..domain.errors import ShapeError, TooLarge
from ..domain.shapes import Shape, check_name, from_arrays, from_points
from . import jsontext


def parse_json(data: bytes | str):
    """JSON text -> Python objects; ShapeError for text that is not JSON or nests deeper
    than any shape does."""
    try:
        with jsontext.collector_paused():
            return jsontext.loads(data)
    except RecursionError:
        raise ShapeError("unreadable", "not valid JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ShapeError("unreadable", f"not valid JSON: {exc}") from None


_ROWS_AT_ONCE = 1 << 16  # rows of a JSON array made into numpy at a time (the interpreter is free between)


def _numbers(value, field: str, integers: bool = False):
    """A nested list of JSON numbers (not strings, not booleans) as an array."""
    if isinstance(value, list) and len(value) > _ROWS_AT_ONCE:
        parts = [_numbers(value[k : k + _ROWS_AT_ONCE], field, integers) for k in range(0, len(value), _ROWS_AT_ONCE)]
        try:
            return np.concatenate(parts)
        except ValueError:
            raise ShapeError("bad-array", f"{field} must be a rectangular array: its rows differ in length") from None
    try:
        a = np.asarray(value)
    except (ValueError, TypeError):
        raise ShapeError("bad-array", f"{field} must be a rectangular array: its rows differ in length") from None
    if a.dtype.kind not in ("iu" if integers else "iuf") and a.size:
        what = "integer vertex indices" if integers else "numbers"
        raise ShapeError(
            "bad-array",
            f"{field} must hold {what}, not {a.dtype.kind == 'b' and 'booleans' or 'strings'}"
            if a.dtype.kind in "bUS"
            else f"{field} must be an array of {what}",
        )
    return a


def read_json(data: Any, name: str | None = None, max_elements: int | None = None) -> Shape:
    """``{"vertices": [[x, y(, z)], ...], "faces": [[i, j, k], ...]}`` or ``"edges"``, as
    text or as already parsed JSON; lists longer than ``max_elements`` are refused before
    any array is made."""
    obj = (
        parse_json(bytes(data) if isinstance(data, bytearray) else data)
        if isinstance(data, (bytes, bytearray, str))
        else data
    )
    if isinstance(obj, dict) and "points" in obj:
        return _read_points(obj, name, max_elements)
    if not isinstance(obj, dict) or "vertices" not in obj:
        raise ShapeError(
            "bad-array",
            'JSON shapes are objects with "vertices" and "faces" or "edges", or point sets with "points" '
            '(and "weights")',
        )
    sizes = {k: len(obj[k]) if isinstance(obj.get(k), list) else 0 for k in ("vertices", "faces", "edges")}
    if max_elements is not None and max(sizes.values()) > max_elements:
        raise TooLarge(
            f"the shape has {sizes['vertices']} vertices and {sizes['faces'] or sizes['edges']} elements, "
            f"more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    unknown = set(obj) - {"vertices", "faces", "edges", "name"}
    if unknown:
        raise ShapeError("bad-array", f"unknown JSON fields: {', '.join(sorted(unknown)[:5])}")
    label = obj.get("name")
    faces = None if obj.get("faces") is None else _numbers(obj["faces"], "faces", integers=True)
    edges = None if obj.get("edges") is None else _numbers(obj["edges"], "edges", integers=True)
    return from_arrays(
        _numbers(obj["vertices"], "vertices"),
        faces=faces,
        edges=edges,
        name=check_name(label) if label is not None else name,
    )


def _read_points(obj: dict, name: str | None, max_elements: int | None) -> Shape:
    """``{"points": [[x, y(, z)], ...], "weights": [w, ...], "name"}``: a point set."""
    unknown = set(obj) - {"points", "weights", "name"}
    if unknown:
        raise ShapeError("bad-array", f"unknown JSON fields of a point set: {', '.join(sorted(unknown)[:5])}")
    n = len(obj["points"]) if isinstance(obj["points"], list) else 0
    if max_elements is not None and n > max_elements:
        raise TooLarge(f"the point set has {n} points, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)")
    weights = obj.get("weights")
    if weights is not None and not (isinstance(weights, list) and all(_is_number(w) for w in weights)):
        raise ShapeError("bad-weights", "weights must be a list of numbers, one a point")
    label = obj.get("name")
    return from_points(
        _numbers(obj["points"], "points"), weights, name=check_name(label) if label is not None else name
    )


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
