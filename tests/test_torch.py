"""The PyTorch bridge: gradcheck in double, float32 and float64, targets of every kind, and
the example of docs/torch.md lowering d^2 by at least 90% (shipped and real hippocampi).
`make test-torch` installs torch and runs this module; without torch it is deselected."""

import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from service.compute import engine  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402
from service.interfaces.torch import shape_distance  # noqa: E402

from factories import deform, ellipse, icosphere  # noqa: E402

pytestmark = pytest.mark.torch
EXAMPLE = re.findall(
    r"^```python\n(.*?)^```", (Path(__file__).resolve().parents[1] / "docs" / "torch.md").read_text(), re.S | re.M
)[0]


def test_gradcheck_in_double():
    x, e = ellipse(16)
    y, f = deform(x, 0.3, seed=2), e
    xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    spec = {"lengthscale": 0.6}
    assert torch.autograd.gradcheck(lambda v: shape_distance(v, e, (y, f), spec), (xt,), eps=1e-6, atol=1e-7)
    s, tf = icosphere(1)
    st = torch.tensor(s, dtype=torch.float64, requires_grad=True)
    target = (deform(s, 0.2), tf)
    assert torch.autograd.gradcheck(
        lambda v: shape_distance(v, tf, target, {"lengthscale": 0.5, "metric": "varifold"}), (st,), eps=1e-6, atol=1e-6
    )


def test_float32_and_the_engine_agree(tmp_path):
    s, f = icosphere(2)
    t = deform(s, 0.2, seed=3)
    path = tmp_path / "t.json"
    path.write_text('{"vertices": %s, "faces": %s}' % (t.tolist(), f.tolist()))
    x = torch.tensor(s, dtype=torch.float32, requires_grad=True)
    d2 = shape_distance(x, torch.as_tensor(f), path, {"lengthscale": 0.4})
    d2.backward()
    assert d2.dtype == torch.float32 and x.grad.dtype == torch.float32
    want = engine.squared_distance(from_arrays(s, faces=f), from_arrays(t, faces=f), {"lengthscale": 0.4})
    assert abs(d2.item() - want.squared_distance) <= 1e-5 * sum(want.self_energies)
    np.testing.assert_allclose(x.grad.numpy(), want.source_gradient, atol=1e-4 * np.abs(want.source_gradient).max())


def test_the_example_registers_one_hippocampus_onto_another(collection, capsys):
    namespace = {}
    exec(compile(EXAMPLE, "docs/torch.md", "exec"), namespace)
    assert namespace["last"] <= 0.1 * namespace["first"]
    assert "lower" in capsys.readouterr().out
    if collection.source == "real":
        _, first, last = namespace["register"](collection.hippocampi[0], collection.hippocampi[1])
        assert last <= 0.1 * first
