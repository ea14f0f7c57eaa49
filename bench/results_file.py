"""Where the bench scripts write what they measured: bench/results/<bench>-<date>.json,
with the bench's name, the time, the machine and the OpenCL device beside the rows."""

from __future__ import annotations

import datetime as dt
import json
import platform
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def write(bench: str, payload: dict, path: Path | None = None, device=None) -> Path:
    now = dt.datetime.now()
    out = path or RESULTS / f"{bench}-{now:%Y%m%d-%H%M%S}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    head = {
        "bench": bench,
        "when": now.isoformat(timespec="seconds"),
        "machine": platform.processor() or platform.machine(),
    }
    if device is not None:
        head["device"] = device.info.__dict__
    out.write_text(json.dumps({**head, **payload}, indent=1))
    print(f"wrote {out}")
    return out
