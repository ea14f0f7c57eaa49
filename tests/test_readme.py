"""The README and docs/api.md run as written: the quick start's `make serve` starts the live
server, then every `sh` block runs in bash and every `python` block in the project's Python,
from the repository's root, one block at a time."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from helpers import free_port

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "api.md"]
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)
PROBLEM = re.compile(r'"type":"/problems/([a-z-]+)"')


def blocks(path: Path, lang: str) -> list[str]:
    return [body for tag, body in FENCE.findall(path.read_text()) if tag == lang]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """`make serve`, exactly as the quick start says, on a free port and an empty store."""
    quick = blocks(ROOT / "README.md", "sh")[0]
    commands = [line.split("#")[0].strip() for line in quick.splitlines()]
    assert commands == ["make serve", "make test"], quick
    port = free_port()
    env = dict(os.environ, CURRENTS_PORT=str(port), CURRENTS_DATA_DIR=str(tmp_path_factory.mktemp("store")))
    proc = subprocess.Popen(
        ["make", "serve"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300  # make may install first
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"make serve exited: {proc.stdout.read().decode()}")
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        else:
            raise RuntimeError("make serve did not answer /health")
        yield env
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


SH = [(p.name, k, b) for p in DOCS for k, b in enumerate(blocks(p, "sh")) if not (p.name == "README.md" and k == 0)]
PY = [(p.name, k, b) for p in DOCS for k, b in enumerate(blocks(p, "python"))]


def test_the_docs_have_runnable_blocks():
    assert len(SH) >= 8 and len(PY) >= 2


@pytest.mark.parametrize("doc,k,block", SH, ids=[f"{d}-sh{k}" for d, k, _ in SH])
def test_shell_block(served, doc, k, block):
    out = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block], cwd=ROOT, env=served, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, f"{doc} block {k} failed:\n{block}\n--- stdout\n{out.stdout}\n--- stderr\n{out.stderr}"
    problems = PROBLEM.findall(out.stdout)
    if "sigma" in block:  # the example of an error
        assert problems == ["invalid-metric"] and "lengthscale = sigma / sqrt(2)" in out.stdout
    else:
        assert problems == [], out.stdout
    assert out.stdout.strip() or out.stderr.strip(), "the block printed nothing"


@pytest.mark.parametrize("doc,k,block", PY, ids=[f"{d}-py{k}" for d, k, _ in PY])
def test_python_block(request, doc, k, block):
    env = None
    if "Client(" in block:  # the client's examples talk to the quick start's server
        served = request.getfixturevalue("served")
        env = dict(served, CURRENTS_URL=f"http://127.0.0.1:{served['CURRENTS_PORT']}")
    out = subprocess.run([sys.executable, "-c", block], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"{doc} block {k} failed:\n{block}\n--- stderr\n{out.stderr}"
    assert out.stdout.strip()
