"""Every result a document cites is in bench/results (a cited run that was pruned, or never
committed, fails here), and every file there is cited or is a committed screenshot."""

import fnmatch
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def cited() -> set[str]:
    names = set()
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        names |= {m.rstrip(".") for m in re.findall(r"bench/results/([A-Za-z0-9_.*-]+)", doc.read_text())}
    return names


def matches(pattern: str, name: str) -> bool:
    return fnmatch.fnmatch(name, pattern) if "*" in pattern else name == pattern or name.startswith(pattern)


def test_every_cited_result_is_there():
    files = [p.name for p in RESULTS.iterdir()]
    missing = [c for c in cited() if not any(matches(c, f) for f in files)]
    assert not missing, missing


def test_every_result_there_is_cited_or_a_screenshot():
    patterns = cited()
    # the one-path runs are the data of the cited one-path-before-after table
    loose = [
        p.name
        for p in RESULTS.iterdir()
        if p.suffix != ".png" and not p.name.startswith("one-path-") and not any(matches(c, p.name) for c in patterns)
    ]
    assert not loose, loose
