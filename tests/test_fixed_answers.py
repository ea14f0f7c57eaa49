"""A refactor changes no answer: the fixed requests of tests/answers/fixed_requests.py give the
bits recorded before the moves (at commit 98d378a, on PoCL's CPU device): distances and
gradients under every metric family and precision, a matrix, a registration, and distances
through the HTTP app and its store. The registration's were recorded again when its
shooting moved onto the device (kernels/lddmm.cl: sums in another order, the same values
to 1e-15), and again when lddmm.cl took sixteen rows a vector and the polynomial exp (the
shooting the same to 1e-15 again; the data term, in single precision, turns that into
changes of 1e-7 of J once a line search's trial point differs), and again when its vertex
passes took sixteen vertices a work-item (2026-12-24: the same to 1e-12 of the numpy
reference, J 3.5e-6 lower relatively after the four iterations of L-BFGS through the
single-precision data term), and again when the reverse pass computed each kernel value once
(2026-12-24: the control points' shares summed in another order; J 3.5e-6 higher
relatively after the four iterations through the single-precision data term), and again when
the lanes were added by halves and the reverse pass's vertices shared out evenly over its
work-items (2026-12-24, afternoon: the double-precision registrations the same to 5e-14; J
3.5e-6 lower relatively after the four iterations through the single-precision data term), and
again when precision auto held an optimiser's data term to 1e-5 of d^2 itself as well
(2026-12-24, evening: this registration's data term, under auto, then summed in double; J
7.2e-7 lower relatively); everything else is 98d378a's. Record again (python
tests/answers/fixed_requests.py tests/answers/recorded.json) only where a change means to
change the bits, and say so."""

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent / "answers"


def test_the_fixed_requests_give_the_recorded_bits():
    sys.path.insert(0, str(HERE))
    from fixed_requests import answers

    recorded = json.loads((HERE / "recorded.json").read_text())
    got = json.loads(json.dumps(answers(), sort_keys=True))
    for section in recorded:
        for key, value in recorded[section].items():
            assert got[section][key] == value, (section, key)
    assert got == recorded
