"""The web page at /, in headless Chromium against a live server (no network but the
server's): upload two files through the page, compute a distance and see its gradient
picture, run a matrix and see the heatmap and the embedding appear, run an atlas of the same
shapes and see its picture."""

import pytest

from browser import driver, screenshot, wait_until
from helpers import Server, free_port

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser():
    drv = driver(1280, 1800)
    yield drv
    drv.quit()


def test_upload_distance_and_matrix_through_the_page(tmp_path, browser, collection):
    from selenium.webdriver.common.by import By

    files = [str(p) for p in collection.hippocampi[:3]]
    with Server(tmp_path / "store", free_port()) as server:
        browser.get(server.url + "/")
        assert "currents-service" in browser.title
        picker = browser.find_element(By.ID, "files")
        browser.execute_script("arguments[0].hidden = false", picker)
        picker.send_keys("\n".join(files))
        wait_until(
            browser,
            lambda d: (
                len(d.find_elements(By.CSS_SELECTOR, "#upload-log li")) == 3
                and len(d.find_elements(By.CSS_SELECTOR, "#shape-rows tr")) == 3
            ),
        )
        log = browser.find_element(By.ID, "upload-log").text
        assert "surface" in log and "error" not in browser.page_source.split("upload-log")[1][:200]
        browser.find_element(By.ID, "lengthscale").clear()
        browser.find_element(By.ID, "lengthscale").send_keys("5")
        browser.find_element(By.ID, "distance-go").click()
        wait_until(browser, lambda d: d.find_element(By.ID, "distance-out").text.startswith("d² ="))
        wait_until(
            browser,
            lambda d: d.execute_script(
                "const i = document.getElementById('gradient-img'); return !i.hidden && i.naturalWidth > 0"
            ),
        )
        shown = browser.find_element(By.ID, "distance-out").text
        screenshot(browser, "web-page-distance.png", tmp_path)
        browser.find_element(By.ID, "all").click()
        browser.find_element(By.ID, "matrix-go").click()
        wait_until(
            browser,
            lambda d: d.execute_script(
                "return ['heatmap-img', 'embedding-img'].every(k => { const i = document.getElementById(k);"
                " return !i.hidden && i.naturalWidth > 0; })"
            ),
            timeout=120,
        )
        assert browser.find_element(By.ID, "matrix-status").text.startswith("succeeded: 3 / 3 pairs")
        screenshot(browser, "web-page-matrix.png", tmp_path)
        # the atlas of the same three (all still ticked), the medoid as its template
        browser.find_element(By.ID, "atlas-lengthscale").clear()
        browser.find_element(By.ID, "atlas-lengthscale").send_keys("7")
        browser.find_element(By.ID, "atlas-iterations").clear()
        browser.find_element(By.ID, "atlas-iterations").send_keys("5")
        browser.find_element(By.ID, "atlas-go").click()
        wait_until(
            browser,
            lambda d: d.execute_script(
                "const i = document.getElementById('atlas-img'); return !i.hidden && i.naturalWidth > 0"
            ),
            timeout=180,
        )
        atlas_status = browser.find_element(By.ID, "atlas-status").text
        assert atlas_status.startswith("succeeded: iteration") and "modes explain" in atlas_status, atlas_status
        browser.execute_script("document.getElementById('atlas').scrollIntoView()")
        screenshot(browser, "web-page-atlas.png", tmp_path)
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
    assert "±" in shown and "ms" in shown
