"""JSON text parsed a little at a time: ``loads`` gives what ``json.loads`` gives, but walks
objects and lists of lists in Python, handing only their small parts (rows, numbers,
strings) to the C decoder. One call of ``json.loads`` on a 60 MB shape holds the
interpreter for seconds, and with it every other thread, the server's event loop too;
here the interpreter changes threads between the parts."""

from __future__ import annotations

import contextlib
import gc
import json
import re
import threading
from typing import Any

_DECODER = json.JSONDecoder()
_SPACE = re.compile(r"[ \t\n\r]*")
FLAT = 1 << 16  # characters of a list of scalars decoded in one C call
MAX_DEPTH = 512  # lists and objects walked in Python; deeper ones go to the C decoder (which refuses)


def _skip(s: str, i: int) -> int:
    """The index of the first character at or after ``i`` that is not JSON whitespace."""
    m = _SPACE.match(s, i)
    assert m is not None  # the pattern matches the empty string
    return m.end()


def loads(data: bytes | bytearray | memoryview | str) -> Any:
    """The value of the JSON text ``data`` (``ValueError`` with ``json``'s message, or
    ``RecursionError`` for nesting too deep, as ``json.loads``)."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError:
            return json.loads(bytes(data))  # UTF-16 or -32: json tells, and rare
    else:
        text = data
    if text.startswith("\ufeff"):
        return json.loads(text)  # json's error for a byte-order mark
    i = _skip(text, 0)
    value, i = _value(text, i, 0)
    i = _skip(text, i)
    if i != len(text):
        raise json.JSONDecodeError("Extra data", text, i)
    return value


def _value(s: str, i: int, depth: int) -> tuple[Any, int]:
    if depth < MAX_DEPTH and i < len(s):
        if s[i] == "{":
            return _object(s, i, depth)
        if s[i] == "[":
            first = _skip(s, i + 1)
            if first < len(s) and s[first] in "[{":
                return _array(s, i, depth)
            close = s.find("]", i)
            if close == -1 or close - i > FLAT:
                return _array(s, i, depth)
    try:
        return _DECODER.raw_decode(s, i)
    except json.JSONDecodeError:
        raise
    except StopIteration:  # raw_decode at the end of the text
        raise json.JSONDecodeError("Expecting value", s, i) from None


def _array(s: str, i: int, depth: int) -> tuple[list[Any], int]:
    out: list[Any] = []
    i = _skip(s, i + 1)
    if s.startswith("]", i):
        return out, i + 1
    next_try = i
    while True:
        # a run of items (rows of numbers, say) in one C call, cut where an item ends a few
        # pages further on; a cut that is not between two items does not decode, and the
        # items are then walked one by one for a while (so that each character is searched
        # and decoded a bounded number of times)
        if i >= next_try:
            cut = s.find("],", i + FLAT, i + 4 * FLAT)
            if cut != -1:
                run = "[" + s[i : cut + 1] + "]"
                try:
                    items, stop = _DECODER.raw_decode(run)
                except (json.JSONDecodeError, RecursionError):
                    stop = -1
                if stop == len(run):
                    out.extend(items)
                    i = _skip(s, cut + 2)
                    continue
            next_try = i + 4 * FLAT
        value, i = _value(s, i, depth + 1)
        out.append(value)
        i = _skip(s, i)
        if s.startswith(",", i):
            i = _skip(s, i + 1)
        elif s.startswith("]", i):
            return out, i + 1
        else:
            raise json.JSONDecodeError("Expecting ',' delimiter", s, i)


def _object(s: str, i: int, depth: int) -> tuple[dict[str, Any], int]:
    out: dict[str, Any] = {}
    i = _skip(s, i + 1)
    if s.startswith("}", i):
        return out, i + 1
    while True:
        if not s.startswith('"', i):
            raise json.JSONDecodeError("Expecting property name enclosed in double quotes", s, i)
        key, i = _DECODER.raw_decode(s, i)
        i = _skip(s, i)
        if not s.startswith(":", i):
            raise json.JSONDecodeError("Expecting ':' delimiter", s, i)
        value, i = _value(s, _skip(s, i + 1), depth + 1)
        out[key] = value
        i = _skip(s, i)
        if s.startswith(",", i):
            i = _skip(s, i + 1)
        elif s.startswith("}", i):
            return out, i + 1
        else:
            raise json.JSONDecodeError("Expecting ',' delimiter", s, i)


_paused = 0
_pause_lock = threading.Lock()


@contextlib.contextmanager
def collector_paused():
    """The cyclic garbage collector off while a large text becomes millions of lists (none
    of them in a cycle): a full collection over them holds the interpreter for a second."""
    global _paused
    with _pause_lock:
        _paused += 1
        gc.disable()
    try:
        yield
    finally:
        with _pause_lock:
            _paused -= 1
            if _paused == 0:
                gc.enable()
