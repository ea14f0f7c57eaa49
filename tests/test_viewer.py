"""The page's 3D viewer, registration panel and matrix table, in headless Chromium against a
live server (WebGL through Chromium's software renderer; no network but the server's): the
viewer draws the first stored shape when the page opens, a distance's source by its gradient
over the target, a registration's source, target and deformed source; the registration's
curve is drawn as it runs; the matrix comes as a table and a CSV download; an atlas's
template is drawn with its subjects and moved along a mode by a slider; the jobs list
cancels, deletes and shows jobs."""

import io

import numpy as np
import pytest

from browser import driver, screenshot, wait_until
from factories import deform, ellipse, write_vtk
from helpers import Server, free_port

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser():
    drv = driver(1280, 2400)
    yield drv
    drv.quit()


def drawn(element) -> np.ndarray:
    """The element's pixels (h, w, 3), as the page shows them."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB")).astype(int)


def ink(pixels: np.ndarray) -> float:
    """The share of pixels that are not the white background."""
    return float((np.abs(pixels - 255).sum(axis=2) > 30).mean())


def test_the_viewer_the_registration_panel_and_the_matrix_table(tmp_path, browser, collection):
    from selenium.webdriver.common.by import By

    with Server(tmp_path / "store", free_port()) as server:
        import httpx

        x, e = ellipse(60)
        paths = [write_vtk(tmp_path / "ring.vtk", x, e), write_vtk(tmp_path / "blob.vtk", deform(x, 0.25, seed=3), e)]
        for p in paths:
            with open(p, "rb") as fh:
                assert httpx.post(server.url + "/shapes", files={"file": (p.name, fh.read())}).status_code == 201
        browser.get(server.url + "/")
        canvas = browser.find_element(By.ID, "viewer")
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#viewer-key li"))
        assert "ring.vtk" in browser.find_element(By.ID, "viewer-key").text  # the first shape, unasked
        diameters = [r["diameter"] for r in httpx.get(server.url + "/shapes").json()["shapes"]]
        suggested = float(browser.find_element(By.ID, "lengthscale").get_attribute("value"))
        assert suggested == pytest.approx(0.1 * np.median(diameters), rel=1e-2)  # filled in from the diameters
        deformation = float(browser.find_element(By.ID, "reg-lengthscale").get_attribute("value"))
        assert deformation == pytest.approx(0.2 * np.median(diameters), rel=1e-2)
        first = drawn(canvas)
        assert 0.002 < ink(first) < 0.5  # a curve's lines on the background, not an empty or a full canvas
        # a distance: the source coloured by its gradient, with arrows, over the faint target
        browser.find_element(By.ID, "lengthscale").clear()
        browser.find_element(By.ID, "lengthscale").send_keys("0.4")
        browser.find_element(By.ID, "distance-go").click()
        wait_until(browser, lambda d: "by its gradient" in d.find_element(By.ID, "viewer-key").text)
        assert browser.find_element(By.ID, "viewer-legend").is_displayed()
        with_gradient = drawn(canvas)
        assert ink(with_gradient) > ink(first)  # the target and the arrows added
        red = (with_gradient[..., 0] > 150) & (with_gradient[..., 1] < 120) & (with_gradient[..., 2] < 120)
        assert red.sum() > 20  # the arrows
        screenshot(browser, "web-page-viewer-gradient.png", tmp_path)
        browser.find_element(By.ID, "view-arrows").click()  # arrows off
        assert ink(drawn(canvas)) < ink(with_gradient)
        # a registration, its curve while it runs, then the three shapes overlaid
        for field, value in (("reg-lengthscale", "0.6"), ("reg-noise", "0.1"), ("reg-iterations", "25")):
            browser.find_element(By.ID, field).clear()
            browser.find_element(By.ID, field).send_keys(value)
        browser.find_element(By.ID, "reg-go").click()
        wait_until(browser, lambda d: d.find_element(By.ID, "reg-status").text.startswith("succeeded"), timeout=180)
        status = browser.find_element(By.ID, "reg-status").text
        first_j, last_j = (float(v) for v in status.split("J ")[1].split(" in ")[0].split(" -> "))
        assert last_j < first_j
        assert ink(drawn(browser.find_element(By.ID, "reg-curve"))) > 0.005
        key = browser.find_element(By.ID, "viewer-key").text
        assert "(source)" in key and "(target)" in key and "deformed" in key
        browser.execute_script("document.getElementById('view').scrollIntoView()")
        screenshot(browser, "web-page-viewer-registration.png", tmp_path)
        # the matrix of both: its numbers as a table beside the pictures, and the CSV
        browser.find_element(By.ID, "all").click()
        browser.find_element(By.ID, "matrix-go").click()
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#matrix-table td"), timeout=120)
        cells = [
            c.text
            for c in browser.find_elements(By.CSS_SELECTOR, "#matrix-table tr")[1].find_elements(By.CSS_SELECTOR, "td")
        ]
        assert float(cells[0]) == 0 and float(cells[1]) > 0
        assert browser.find_element(By.ID, "matrix-csv-link").get_attribute("href").startswith("blob:")
        # the jobs list: the registration shown again from its row, after another shape was drawn
        browser.execute_script("document.getElementById('view-shape').dispatchEvent(new Event('change'))")
        wait_until(browser, lambda d: "deformed" not in d.find_element(By.ID, "viewer-key").text)
        row = "#job-rows tr[data-status='succeeded']"
        wait_until(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, row)) == 2)
        rows = {r.find_element(By.CSS_SELECTOR, "td").text: r for r in browser.find_elements(By.CSS_SELECTOR, row)}
        assert set(rows) == {"matrix", "registration"}
        rows["registration"].find_element(By.CSS_SELECTOR, "button[data-action='show']").click()
        wait_until(browser, lambda d: "deformed" in d.find_element(By.ID, "viewer-key").text)
        key = browser.find_element(By.ID, "viewer-key").text
        assert "ring.vtk (source)" in key and "blob.vtk (target)" in key
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors


def test_the_atlas_in_the_viewer_its_modes_slider_and_the_jobs_list(tmp_path, browser):
    from selenium.webdriver.common.by import By

    from helpers import endless_registration

    with Server(tmp_path / "store", free_port()) as server:
        import httpx

        x, e = ellipse(40)
        ids = []
        for i in range(4):
            p = write_vtk(tmp_path / f"s{i}.vtk", deform(x, 0.15, seed=10 + i), e)
            with open(p, "rb") as fh:
                r = httpx.post(server.url + "/shapes", files={"file": (p.name, fh.read())})
            assert r.status_code == 201
            ids.append(r.json()["id"])
        browser.get(server.url + "/")
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#viewer-key li"))
        canvas = browser.find_element(By.ID, "viewer")
        # an atlas of the four, then its first mode from -2 to +2 standard deviations
        browser.find_element(By.ID, "all").click()
        for field, value in (("atlas-noise", "0.1"), ("atlas-iterations", "15")):
            browser.find_element(By.ID, field).clear()
            browser.find_element(By.ID, field).send_keys(value)
        browser.find_element(By.ID, "atlas-go").click()
        wait_until(browser, lambda d: "of 4 subjects" in d.find_element(By.ID, "viewer-key").text, timeout=180)
        assert "template" in browser.find_element(By.ID, "viewer-key").text
        modes = browser.find_elements(By.CSS_SELECTOR, "#atlas-mode option")
        assert len(modes) >= 1 and "% of the variance" in modes[0].text
        at_zero = drawn(canvas)
        assert ink(at_zero) > 0.002
        slide = "const s = document.getElementById('atlas-sd'); s.value = arguments[0];"
        slide += "s.dispatchEvent(new Event('input'))"
        shown = {}
        for sd in (2, -2):
            browser.execute_script(slide, sd)
            wait_until(browser, lambda d, sd=sd: f"at {sd:+d} sd" in d.find_element(By.ID, "viewer-key").text)
            assert browser.find_element(By.ID, "atlas-sd-value").text == f"{sd:+d} sd"
            shown[sd] = drawn(canvas)
        # the camera stays while the slider moves, so the drawn shape itself changed

        def changed(a, b):
            return float((np.abs(a - b).sum(axis=2) > 60).mean())

        assert changed(shown[2], at_zero) > 0.001 and changed(shown[2], shown[-2]) > 0.001
        browser.execute_script("document.getElementById('view').scrollIntoView()")
        browser.execute_script(slide, 2)
        screenshot(browser, "web-page-viewer-atlas.png", tmp_path)
        # the jobs list: a registration started elsewhere shows up running; cancel, delete
        job = httpx.post(server.url + "/registrations", json=endless_registration(ids[0], ids[1])).json()["job_id"]
        browser.find_element(By.ID, "jobs-refresh").click()
        row = f"#job-rows tr[data-job='{job}']"
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row + " button[data-action='cancel']"))
        listed = browser.find_elements(By.CSS_SELECTOR, "#job-rows tr")
        kinds = {r.find_element(By.CSS_SELECTOR, "td").text for r in listed}
        assert kinds == {"atlas", "registration"}
        browser.find_element(By.CSS_SELECTOR, row + " button[data-action='cancel']").click()
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row + "[data-status='cancelled']"), timeout=30)
        assert httpx.get(f"{server.url}/jobs/{job}").json()["status"] == "cancelled"
        browser.find_element(By.CSS_SELECTOR, row + " button[data-action='resume']").click()  # it runs again
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row + " button[data-action='cancel']"))
        assert httpx.get(f"{server.url}/jobs/{job}").json()["status"] in ("queued", "running")
        browser.find_element(By.CSS_SELECTOR, row + " button[data-action='cancel']").click()
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row + "[data-status='cancelled']"), timeout=30)
        browser.find_element(By.CSS_SELECTOR, row + " button[data-action='delete']").click()
        wait_until(browser, lambda d: not d.find_elements(By.CSS_SELECTOR, row))
        assert httpx.get(f"{server.url}/jobs/{job}").status_code == 404
        # the atlas's row shows it again after something else was drawn
        browser.execute_script("document.getElementById('view-shape').dispatchEvent(new Event('change'))")
        wait_until(browser, lambda d: "template" not in d.find_element(By.ID, "viewer-key").text)
        atlas_row = browser.find_elements(By.CSS_SELECTOR, "#job-rows tr[data-status='succeeded']")[0]
        atlas_row.find_element(By.CSS_SELECTOR, "button[data-action='show']").click()
        wait_until(browser, lambda d: "of 4 subjects" in d.find_element(By.ID, "viewer-key").text)
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors


def test_point_sets_on_the_page(tmp_path, browser):
    from selenium.webdriver.common.by import By

    with Server(tmp_path / "store", free_port()) as server:
        import httpx

        rng = np.random.default_rng(4)
        for k in range(2):
            x = rng.normal(size=(80, 3)) + 0.3 * k
            csv = "x,y,z,w\n" + "".join(f"{a},{b},{c},{1 + k}\n" for a, b, c in x.tolist())
            r = httpx.post(server.url + "/shapes", files={"file": (f"cloud{k}.csv", csv.encode())})
            assert r.status_code == 201 and r.json()["kind"] == "points"
        browser.get(server.url + "/")
        wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#viewer-key li"))
        assert ink(drawn(browser.find_element(By.ID, "viewer"))) > 0.001  # the points
        assert browser.find_element(By.ID, "metric").get_attribute("value") == "measure"  # what point sets take
        browser.find_element(By.ID, "distance-go").click()
        wait_until(browser, lambda d: "by its gradient" in d.find_element(By.ID, "viewer-key").text)
        assert browser.find_element(By.ID, "distance-out").text.startswith("d² = ")
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
