"""Host headers: only the names allowed, only in the form name[:port] (an adversarial review
got `127.0.0.1:18101@evil.com` and `localhost:abc` answered, and `testserver` allowed by
default)."""

import pytest
from fastapi.testclient import TestClient

from service.api.security import host_name
from service.app import create_app
from service.settings import Settings

from helpers import assert_problem

DEFAULT = Settings.model_fields["allowed_hosts"].default


@pytest.mark.parametrize(
    "host, name",
    [
        ("127.0.0.1", "127.0.0.1"),
        ("127.0.0.1:8000", "127.0.0.1"),
        ("LocalHost:1", "localhost"),
        ("[::1]:80", "[::1]"),
        ("shapes.lab.example", "shapes.lab.example"),
        ("127.0.0.1:18101@evil.com", None),
        ("localhost:abc", None),
        ("localhost:", None),
        ("localhost:99999", None),
        ("", None),
        ("a b", None),
        ("evil.com/x", None),
        ("localhost:80:80", None),
        ("[::1", None),
        (".example", None),
    ],
)
def test_a_host_header_is_a_name_and_a_port(host, name):
    assert host_name(host) == name


@pytest.mark.parametrize("host", ["127.0.0.1:18101@evil.com", "localhost:abc", "testserver", "evil.example"])
def test_the_default_answers_only_this_machines_names(tmp_path, host):
    assert "testserver" not in DEFAULT
    with TestClient(create_app(Settings(data_dir=tmp_path, allowed_hosts=DEFAULT))) as c:
        assert_problem(c.get("/shapes", headers={"host": host}), 400)
        assert c.get("/shapes", headers={"host": "127.0.0.1:8000"}).status_code == 200
        assert c.get("/shapes", headers={"host": "[::1]:8000"}).status_code == 200


def test_any_name_still_needs_the_form(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, allowed_hosts="*"))) as c:
        assert c.get("/shapes", headers={"host": "shapes.lab.example"}).status_code == 200
        assert_problem(c.get("/shapes", headers={"host": "localhost:abc"}), 400)
