"""The kernels call none of PoCL's built-in vector functions (vloadN, vstoreN, convert_...):
a PoCL built for many CPUs may compile the kernel for one instruction set and its built-in
library for another (PyPI's PoCL 3.0 on AMD Zen 4), and a 16-lane vector passed across that
boundary made LLVM abort, hang or drop the kernel. ``kernels/vectors.h`` writes them as plain
loads, stores and casts; this test keeps them out of every kernel source."""

import re
from pathlib import Path

import pytest

KERNELS = Path(__file__).resolve().parents[1] / "kernels"
SOURCES = sorted([*KERNELS.glob("*.cl"), *KERNELS.glob("*.h"), Path(__file__).parent / "kexp.cl"])
BUILTIN = re.compile(
    r"\b(vload|vstore)(_half)?\d*\s*\(|\bconvert_[a-z]+\d*(_sat)?(_rt[enpz])?\s*\(|CAT\((vload|vstore|convert_)"
)


def _code(text: str) -> str:
    """``text`` without its comments."""
    return re.sub(r"/\*.*?\*/|//[^\n]*", "", text, flags=re.S)


@pytest.mark.parametrize("path", SOURCES, ids=[p.name for p in SOURCES])
def test_no_kernel_calls_a_builtin_vector_function(path):
    found = BUILTIN.findall(_code(path.read_text()))
    assert not found, f"{path.name} calls {found}: use VLOAD_AS, VSTORE_AS or CONVERT (kernels/vectors.h)"


def test_the_check_finds_what_it_looks_for():
    assert BUILTIN.search("x = vload16(0, p);") and BUILTIN.search("CAT(convert_float, VW)(d)")
    assert BUILTIN.search("convert_long8_sat_rtz(x)") and not BUILTIN.search("VLOAD_AS(__global, real, 0, p)")
