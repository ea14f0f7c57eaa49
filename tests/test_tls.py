"""HTTPS from `currents serve` itself (CURRENTS_TLS_CERT and CURRENTS_TLS_KEY): the API and
the page over TLS with the connection guards in place, and files that cannot serve refused
at start with one line."""

import subprocess

import httpx
import pytest

from helpers import Server, free_port, serve_and_exit

pytestmark = pytest.mark.slow


def certificate(folder, name="server"):
    """A self-signed certificate for 127.0.0.1 and its key: (cert path, key path)."""
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    request = "req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=127.0.0.1 -addext subjectAltName=IP:127.0.0.1"
    command = ["openssl", *request.split(), "-keyout", str(key), "-out", str(cert)]
    subprocess.run(command, check=True, capture_output=True)
    return cert, key


def test_the_service_answers_https_with_its_certificate(tmp_path):
    cert, key = certificate(tmp_path)
    with Server(tmp_path / "store", free_port(), CURRENTS_TLS_CERT=str(cert), CURRENTS_TLS_KEY=str(key)) as server:
        assert server.url.startswith("https://")
        assert server.get("/health").json()["status"] == "ok"
        body = {"vertices": [[0, 0], [1, 0], [1, 1]], "edges": [[0, 1], [1, 2]]}
        r = httpx.post(server.url + "/shapes", json=body, verify=server.verify)
        assert r.status_code == 201, r.text
        assert "<canvas" in server.get("/").text
        with pytest.raises(httpx.TransportError):  # plain HTTP on the same port gets no answer
            httpx.get(server.url.replace("https", "http") + "/health", timeout=5).raise_for_status()
        with pytest.raises(httpx.ConnectError):  # nor does a client that does not trust the certificate
            httpx.get(server.url + "/health", timeout=5)


def test_tls_files_that_cannot_serve_refuse_to_start_with_one_line(tmp_path):
    cert, key = certificate(tmp_path)
    other_cert, _ = certificate(tmp_path, "other")
    cases = [
        ({"CURRENTS_TLS_CERT": str(cert)}, "CURRENTS_TLS_CERT is set but CURRENTS_TLS_KEY is not"),
        ({"CURRENTS_TLS_KEY": str(key)}, "CURRENTS_TLS_KEY is set but CURRENTS_TLS_CERT is not"),
        ({"CURRENTS_TLS_CERT": str(tmp_path / "none.pem"), "CURRENTS_TLS_KEY": str(key)}, "no file"),
        ({"CURRENTS_TLS_CERT": str(other_cert), "CURRENTS_TLS_KEY": str(key)}, "not a PEM certificate and its key"),
        ({"CURRENTS_TLS_CERT": str(key), "CURRENTS_TLS_KEY": str(key)}, "not a PEM certificate and its key"),
    ]
    for n, (env, message) in enumerate(cases):
        out = serve_and_exit(env, tmp_path / f"store-{n}")
        assert out.returncode == 2, out
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and lines[0].startswith("currents serve: "), out.stderr
