"""The inspector page in a real browser: headless Chromium (Debian's package) driven by
Selenium, against a real `viik serve` on loopback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from PIL import Image

from viik.server_process import ServerProcess

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and DRIVER), reason="make install puts Chromium and its driver there")


def _browser(download_dir: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1200,1800", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-default-apps"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    return webdriver.Chrome(service=Service(DRIVER), options=options)


def _requested_urls(driver) -> list[str]:
    urls = []
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            urls.append(message["params"]["request"]["url"])
    return urls


def _wait(driver, condition, timeout: float = 60):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout).until(condition)


def test_the_page_solves_and_shows_errors_without_leaving_loopback(rendered_views, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    meta = json.loads((rendered_views / "views.json").read_text())
    views = [str(rendered_views / f) for f in meta["views"].values()]
    small = tmp_path / "front.png"           # a view of the wrong size, named as the rig's front view
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(small)
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        driver = _browser(tmp_path)
        try:
            driver.get(f"{server.url}/ui")
            _wait(driver, lambda d: d.find_element(By.ID, "model").text.startswith("model: viik"))
            driver.find_element(By.ID, "views").send_keys("\n".join(views))
            driver.find_element(By.ID, "joints").clear()
            driver.find_element(By.ID, "joints").send_keys(" ".join(map(str, meta["robot_configuration"])))
            Select(driver.find_element(By.ID, "scene")).select_by_value("env-3")
            driver.find_element(By.ID, "solve").click()
            _wait(driver, lambda d: d.find_element(By.ID, "results").is_displayed()
                  and d.execute_script("return document.getElementById('picture').naturalWidth") > 300)
            rows = driver.find_elements(By.CSS_SELECTOR, "#goals tbody tr")
            summary = driver.find_element(By.ID, "summary").text
            assert rows and "goals verified free" in summary and "calibration agreement" in summary, summary
            assert not driver.find_element(By.ID, "error").is_displayed()
            driver.save_screenshot(str(tmp_path / "page.png"))
            # an image of the wrong size: the server's message, on the page
            driver.find_element(By.ID, "views").clear()
            driver.find_element(By.ID, "views").send_keys("\n".join([str(small)] + [v for v in views
                                                                                  if not v.endswith("front.png")]))
            driver.find_element(By.ID, "solve").click()
            _wait(driver, lambda d: d.find_element(By.ID, "error").is_displayed())
            error = driver.find_element(By.ID, "error").text
            assert "invalid_image" in error and "64x64" in error and "images.front" in error, error
            # a bad rig file: its field named
            bad_rig = tmp_path / "rig.json"
            bad_rig.write_text(json.dumps({"views": [dict(v, frame="ros") for v in meta["rig"]["views"]]}))
            driver.find_element(By.ID, "views").clear()
            driver.find_element(By.ID, "views").send_keys("\n".join(views))
            driver.find_element(By.ID, "rig").send_keys(str(bad_rig))
            driver.find_element(By.ID, "solve").click()
            _wait(driver, lambda d: "invalid_rig" in d.find_element(By.ID, "error").text)
            assert "rig.views[0].frame" in driver.find_element(By.ID, "error").text
            urls = _requested_urls(driver)
        finally:
            driver.quit()
    assert any(u.endswith("/v1/inspect") for u in urls) and any(u.endswith("/v1/solve") for u in urls)
    for url in urls:
        parsed = urlparse(url)
        assert parsed.scheme == "data" or parsed.hostname == "127.0.0.1", url
