"""Schemathesis against a real uvicorn process: every operation of openapi.json, examples,
coverage, fuzzing and stateful sequences through its links; no 5xx, no response outside
the schema (`make fuzz` runs it longer: CURRENTS_FUZZ_EXAMPLES)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import Server, free_port

pytestmark = pytest.mark.slow
FUZZ_KEY = "fuzz-key-of-one-tenant"


def test_schemathesis_finds_no_5xx_and_no_schema_violation(tmp_path):
    cli = shutil.which("schemathesis") or str(Path(sys.executable).with_name("schemathesis"))
    examples = os.environ.get("CURRENTS_FUZZ_EXAMPLES", "20")
    # with keys: the operations are fuzzed as an authenticated caller (and without, they answer 401)
    with Server(tmp_path / "store", free_port(), CURRENTS_API_KEYS=FUZZ_KEY) as server:
        out = subprocess.run(
            [
                cli,
                "run",
                f"{server.url}/openapi.json",
                "--checks",
                "all",
                "--header",
                f"Authorization: Bearer {FUZZ_KEY}",
                # a cursor or an id the service never gave is schema-valid and rightly refused
                "--exclude-checks",
                "positive_data_acceptance",
                "--max-examples",
                examples,
                "--workers",
                "1",
                "--seed",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=900,
        )
    tail = out.stdout[-3000:]
    assert out.returncode == 0, tail
    generated = [line for line in out.stdout.splitlines() if "generated" in line]
    print(generated[-1] if generated else tail)
    assert generated and "passed" in generated[-1]
