"""What the tests share: HTTP helpers, a real server process, free ports, job polling."""

import os
import signal
import socket
import ssl
import subprocess
import sys
import time

import httpx
import numpy as np

PROBLEM = "application/problem+json"

# one metric of each family, for tests that go through all of them
METRIC_FAMILIES = [
    {"metric": "currents"},
    {"metric": "varifold"},
    {"metric": "varifold", "orientation": "unoriented"},
    {"metric": "normal_cycles"},
]


def upload_arrays(client, x, el, name=None):
    key = "faces" if np.shape(el)[1] == 3 else "edges"
    body = {"vertices": np.asarray(x).tolist(), key: np.asarray(el).tolist()}
    if name:
        body["name"] = name
    r = client.post("/shapes", json=body)
    assert r.status_code in (200, 201), r.text
    return r.json()


def endless_registration(source: str, target: str) -> dict:
    """A registration request that runs until it is cancelled (a narrow kernel, no
    tolerance, 100,000 iterations): for tests of what runs beside it, and of cancelling."""
    return {
        "source": source,
        "target": target,
        "metric": {"lengthscale": 0.05},
        "deformation": {"lengthscale": 0.1},
        "noise_std": 0.001,
        "max_iterations": 100000,
        "tolerance": 0,
    }


def submit_matrix(runner, ids, metric, kind="curve", dim=2) -> str:
    """A matrix job submitted to the runner as the API would, without the API's checks (a
    job over ids the store may not hold): its id."""
    from service.domain.metrics import BoundMetric, MetricSpec
    from service.jobs.kinds import MatrixJob

    bound = BoundMetric(MetricSpec.parse(metric).for_kind(kind), kind, dim)
    return runner.submit(MatrixJob(list(ids), None, bound, runner.tile_evaluations))


def assert_problem(r, status, detail=None, startswith=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    assert set(body) >= {"type", "title", "status", "detail"} and body["status"] == status
    if detail is not None:
        assert body["detail"] == detail
    if startswith is not None:
        assert body["detail"].startswith(startswith), body["detail"]
    return body


def wait(client, job_id, statuses=("succeeded", "failed", "cancelled"), timeout=60, headers=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}", headers=headers).json()
        if job["status"] in statuses:
            return job
        time.sleep(0.02)
    raise AssertionError(f"job still {job['status']} after {timeout} s")


def assert_progress_then_cancel(c, job_id, total):
    """Poll until several intermediate progress values were seen, cancel, and check that
    the job stops counting within a second or two. Returns the time the cancel took."""
    seen = set()
    deadline = time.monotonic() + 120
    while len([v for v in seen if 0 < v < total]) < 3 and time.monotonic() < deadline:
        seen.add(c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"])
        time.sleep(0.01)
    assert len([v for v in seen if 0 < v < total]) >= 3, seen  # intermediate values were seen
    assert_problem(c.get(f"/jobs/{job_id}/result"), 409)
    t0 = time.monotonic()
    r = c.delete(f"/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    time.sleep(1.5)
    done = c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"]
    time.sleep(0.5)
    job = c.get(f"/jobs/{job_id}").json()
    assert job["status"] == "cancelled" and job["progress"]["done_pairs"] == done < total
    return time.monotonic() - t0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command(port: int) -> list[str]:
    """``currents serve`` on ``port`` as a command line of this Python."""
    return [sys.executable, "-m", "service", "serve", "--port", str(port)]


class Server:
    """``currents serve`` in a process of its own on ``port``; with CURRENTS_TLS_CERT in
    ``env``, over HTTPS, that certificate trusted by ``get``."""

    def __init__(self, data_dir, port, **env):
        self.data_dir, self.port, self.env = data_dir, port, env
        tls = "CURRENTS_TLS_CERT" in env
        self.verify = ssl.create_default_context(cafile=env["CURRENTS_TLS_CERT"]) if tls else True
        self.url = f"{'https' if tls else 'http'}://127.0.0.1:{port}"

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.url + path, verify=self.verify, **kw)

    def __enter__(self):
        env = dict(os.environ, CURRENTS_DATA_DIR=str(self.data_dir), **self.env)
        self.proc = subprocess.Popen(
            [*serve_command(self.port), "--log-level", "warning"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stdout.read().decode()}")
            try:
                if self.get("/health", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.2)
        raise RuntimeError("server did not answer /health within 60 s")

    def __exit__(self, *exc):
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def serve_and_exit(env: dict, data_dir, read_only=False) -> subprocess.CompletedProcess:
    """``currents serve`` with ``env``, for one that is expected to refuse to start (60 s at
    most); ``read_only``: its data directory mounted read-only
    (a bind mount in a mount namespace of its own, as root; file modes otherwise)."""
    cmd = [*serve_command(free_port()), "--data-dir", str(data_dir)]
    if read_only:
        data_dir.mkdir(parents=True, exist_ok=True)
        if os.geteuid() == 0:  # root writes through file modes
            d = str(data_dir)
            cmd = [
                "unshare",
                "-m",
                "sh",
                "-c",
                f'mount --bind "{d}" "{d}" && mount -o remount,bind,ro "{d}" && exec "$@"',
                "sh",
                *cmd,
            ]
        else:
            data_dir.chmod(0o555)
    return subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True, timeout=60)


def downgrade_store(data_dir, undo: str, version: int) -> None:
    """Make the (closed) store in ``data_dir`` look like one of an earlier ``version``: the
    SQL ``undo`` takes away what that version lacked, and the version stamp is set back."""
    import sqlite3

    conn = sqlite3.connect(os.path.join(data_dir, "currents.sqlite3"))
    conn.execute(undo)
    conn.execute(f"PRAGMA user_version = {version}")
    conn.commit()
    conn.close()
