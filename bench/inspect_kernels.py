"""What PoCL's kernel compiler makes of each pair-kernel variant.

Builds each variant in a fresh PoCL kernel cache (POCL_CACHE_DIR), disassembles the
kernel library PoCL leaves there with objdump, and counts what matters for speed: vector
instructions on ymm (AVX2, 8 floats) and zmm (AVX-512, 16 floats) registers, stack
traffic (spills), calls and the size of the code. Run once per PoCL (select it with
CURRENTS_OPENCL_DEVICE).

    python bench/inspect_kernels.py
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

VARIANTS = [
    {"vw": 8, "exp_impl": 0, "double": False},
    {"vw": 16, "exp_impl": 0, "double": False},
    {"vw": 16, "exp_impl": 2, "double": False},
    {"vw": 8, "exp_impl": 0, "double": True},
    {"vw": 8, "exp_impl": 2, "double": True},
    {"vw": 16, "exp_impl": 0, "double": True},
]


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--one":
        return build_one(json.loads(sys.argv[2]))
    print(f"{'variant':<34} {'grad':>5} {'insns':>7} {'ymm':>6} {'zmm':>6} {'rsp refs':>9} {'calls':>6}")
    for v in VARIANTS:
        for grad in (False, True):
            with tempfile.TemporaryDirectory() as cache:
                env = dict(os.environ, POCL_CACHE_DIR=cache)
                subprocess.run([sys.executable, __file__, "--one", json.dumps(dict(v, grad=grad))], env=env, check=True)
                libs = list(Path(cache).rglob("*.so"))
                text = subprocess.run(
                    ["objdump", "-d", "--no-show-raw-insn", str(libs[0])], capture_output=True, text=True
                ).stdout
            insns = [line for line in text.splitlines() if re.match(r"\s+[0-9a-f]+:\t", line)]
            count = lambda pat: sum(1 for line in insns if re.search(pat, line))  # noqa: E731
            spills, calls = count(r"\(%rsp\)"), count(r"\bcall")
            name = ",".join(f"{k}={int(x) if isinstance(x, bool) else x}" for k, x in v.items())
            print(
                f"{name:<34} {str(grad):>5} {len(insns):>7} {count('%ymm'):>6} {count('%zmm'):>6} "
                f"{spills:>9} {calls:>6}"
            )
    return 0


def build_one(v: dict) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import numpy as np

    from service.compute.device import default_device
    from service.domain.metrics import MetricSpec, plan
    from service.domain.shapes import from_arrays

    x = np.random.default_rng(0).standard_normal((30, 3))
    s = from_arrays(x, faces=np.arange(30).reshape(10, 3))
    p = plan(MetricSpec.parse({"lengthscale": 1.0, "precision": "double" if v["double"] else "single"}), s).terms[0]
    dev = default_device()
    kern = dev.kernel(p.kernel, vw=v["vw"], exp_impl=v["exp_impl"])
    dev.pair_sums(kern, dev.pack([p.elements.fields], kern), np.array([[0, 0]]), with_grad=v["grad"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
