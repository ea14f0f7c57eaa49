"""Headless Chromium (Debian's chromium + chromium-driver) driven by selenium, with every
host but the loopback one unresolvable: what a page shows here, it shows offline."""

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def ensure_chromium() -> None:
    """Install Debian's chromium and chromium-driver when missing and we may (root, apt);
    otherwise the test cannot run here."""
    if os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER):
        return
    if os.geteuid() == 0 and shutil.which("apt-get"):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env, capture_output=True)
        subprocess.run(
            ["apt-get", "install", "-y", "-qq", "chromium", "chromium-driver"], check=True, env=env, capture_output=True
        )
        return
    pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")


def driver(width: int = 1400, height: int = 1000):
    """A selenium Chrome driver on headless Chromium that resolves only 127.0.0.1."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    ensure_chromium()
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="currents-chromium-")
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        f"--window-size={width},{height}",
        # the network is closed: a page that needs a CDN, a font host or any other
        # address than the server's fails to load it
        "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
        "--proxy-server=http://0.0.0.0:9",
        "--proxy-bypass-list=127.0.0.1",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def screenshot(drv, name: str, tmp_path: Path) -> Path:
    """Save a PNG of the page: into $CURRENTS_SCREENSHOTS when set (bench/results keeps the
    committed ones), else beside the test's temporary files."""
    folder = Path(os.environ.get("CURRENTS_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    drv.save_screenshot(str(path))
    assert path.stat().st_size > 10_000, "an empty page"
    return path


def wait_until(drv, condition, timeout=60):
    """``condition(drv)``'s first true value, polled until ``timeout`` seconds."""
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(drv, timeout).until(lambda d: condition(d))
