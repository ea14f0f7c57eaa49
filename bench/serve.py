"""A real `currents serve` for the bench scripts: a fresh data directory, a free loopback
port, started and waited for, stopped with SIGINT."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(
    env: dict | None = None, data_dir: str | None = None, port: int | None = None, log_level: str = "warning"
) -> tuple[subprocess.Popen, str]:
    """(the server process, its URL) once /health answers; ``env`` adds CURRENTS_* settings."""
    port = port or free_port()
    data_dir = data_dir or tempfile.mkdtemp(prefix="currents-bench-")
    full = dict(os.environ, CURRENTS_DATA_DIR=data_dir, **(env or {}))
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--port", str(port), "--log-level", log_level],
        cwd=ROOT,
        env=full,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not come up")


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def server(env: dict | None = None, **kw):
    """``with server() as (proc, url):`` a server for the block."""
    proc, url = start(env, **kw)
    try:
        yield proc, url
    finally:
        stop(proc)
