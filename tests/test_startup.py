"""A service that was asked for keys never starts open, and a data directory it cannot write
is refused at start: one line saying why, no traceback, no server answering 500s."""

import hashlib
import os
import subprocess
import sys

import pytest
from fastapi.testclient import TestClient

from service.api.security import BadKeys
from service.app import create_app
from service.settings import Settings
from service.store.directory import DirectoryUnusable

from helpers import serve_and_exit


def digest(key):
    return hashlib.sha256(key.encode()).hexdigest()


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"api_keys": " , "}, "CURRENTS_API_KEYS set, but no API key in it"),
        ({"api_keys": ""}, "CURRENTS_API_KEYS set, but no API key in it"),
        ({"api_keys_file": "comment-only"}, "CURRENTS_API_KEYS_FILE set, but no API key in it"),
        ({"api_keys_file": "missing"}, "cannot be read: No such file or directory"),
        ({"api_keys_file": "not-a-digest"}, "line 2: not a SHA-256 hex digest"),
        ({"admin_keys": ","}, "CURRENTS_ADMIN_KEYS set, but no API key in it"),
        ({"api_keys": "k", "admin_keys": " "}, "CURRENTS_ADMIN_KEYS is set, but holds no key"),
    ],
)
def test_keys_asked_for_but_unusable_refuse_to_start(tmp_path, settings, message):
    files = {"comment-only": "# nobody yet\n\n", "not-a-digest": f"{digest('x')}\nswordfish\n"}
    if "api_keys_file" in settings:
        name = settings["api_keys_file"]
        if name in files:
            (tmp_path / name).write_text(files[name])
        settings = {**settings, "api_keys_file": tmp_path / name}
    with pytest.raises(BadKeys) as err:
        create_app(Settings(data_dir=tmp_path / "store", **settings))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_keys_file_line_may_end_in_a_comment(tmp_path):
    keys = tmp_path / "keys.txt"
    keys.write_text(f"# lab keys\n{digest('alice-key')}   # alice, 2026-12\n{digest('bob-key').upper()}#bob\n")
    with TestClient(create_app(Settings(data_dir=tmp_path / "store", api_keys_file=keys))) as c:
        for key in ("alice-key", "bob-key"):
            assert c.get("/shapes", headers={"Authorization": f"Bearer {key}"}).status_code == 200
        assert c.get("/shapes").status_code == 401
        assert c.get("/shapes", headers={"Authorization": "Bearer # alice, 2026-12"}).status_code == 401


def test_a_data_directory_that_cannot_be_written_is_refused(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(DirectoryUnusable, match="cannot be written"):
        with TestClient(create_app(Settings(data_dir=blocker / "store"))):
            pass


@pytest.mark.slow
def test_the_serve_command_refuses_with_one_line(tmp_path):
    cases = [
        ({"CURRENTS_API_KEYS": " , "}, "CURRENTS_API_KEYS set, but no API key in it", False),
        ({"CURRENTS_API_KEYS_FILE": str(tmp_path / "nowhere.txt")}, "cannot be read", False),
        ({}, "cannot be written: Read-only file system" if os.geteuid() == 0 else "cannot be written", True),
    ]
    for n, (env, message, read_only) in enumerate(cases):
        out = serve_and_exit(env, tmp_path / f"store-{n}", read_only)
        assert out.returncode == 2, out
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and lines[0].startswith("currents serve: "), out.stderr


def test_the_app_starts_without_the_registration_optimiser():
    """scipy.optimize (half a second, tens of MB) is imported when a registration runs."""
    code = "import sys, service.app; print(sorted(m for m in sys.modules if m.startswith('scipy')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out
