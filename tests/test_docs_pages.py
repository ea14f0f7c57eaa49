"""/docs and /redoc render offline in headless Chromium, and Swagger's "Try it out" sends a
request that passes validation as it stands."""

import json
from pathlib import Path

import pytest

from browser import driver, screenshot
from helpers import Server, free_port

pytestmark = pytest.mark.slow
OPENAPI = json.loads((Path(__file__).resolve().parents[1] / "openapi.json").read_text())


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("store"), free_port()) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    drv = driver()
    yield drv
    drv.quit()


def wait_for(drv, css, count=1, timeout=30):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(drv, timeout).until(lambda d: len(d.find_elements(By.CSS_SELECTOR, css)) >= count)
    return drv.find_elements(By.CSS_SELECTOR, css)


def test_swagger_ui_renders_every_operation_offline(server, browser, tmp_path):
    browser.get(server.url + "/docs")
    n_ops = sum(len(p) for p in OPENAPI["paths"].values())
    blocks = wait_for(browser, ".opblock", n_ops)
    assert len(blocks) == n_ops
    shown = {b.find_element("css selector", ".opblock-summary-path").get_attribute("data-path") for b in blocks}
    assert shown == set(OPENAPI["paths"])
    screenshot(browser, "docs-offline.png", tmp_path)
    # nothing was fetched from anywhere but the server
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == [], errors


def test_try_it_out_sends_a_valid_distance_request(server, browser):
    from selenium.webdriver.common.by import By

    browser.get(server.url + "/docs#/distances/compute_distance")
    block = wait_for(browser, "#operations-distances-compute_distance")[0]
    if "is-open" not in block.get_attribute("class"):
        block.find_element(By.CSS_SELECTOR, ".opblock-summary").click()
    wait_for(browser, "#operations-distances-compute_distance .try-out__btn")[0].click()
    body = wait_for(browser, "#operations-distances-compute_distance textarea.body-param__text")[0]
    sent = json.loads(body.get_attribute("value"))
    assert sent["metric"]["lengthscale"] == 1.0 and sent["metric"]["metric"] == "currents"
    browser.find_element(By.CSS_SELECTOR, "#operations-distances-compute_distance .execute").click()
    status = wait_for(
        browser, "#operations-distances-compute_distance .live-responses-table tbody .response-col_status"
    )[0]
    # the example's ids are placeholders: the body passed validation, the shape is unknown
    assert status.text.strip().startswith("404"), status.text


def test_redoc_renders_offline(server, browser, tmp_path):
    browser.get(server.url + "/redoc")
    wait_for(browser, "[data-section-id]", 5)
    text = browser.find_element("css selector", "body").text
    for summary in ("Compute Distance", "Create Matrix Job", "Upload Shape", "Get Shape Geometry"):
        assert summary in text
    screenshot(browser, "redoc-offline.png", tmp_path)
