"""The inspector page in headless Chromium against a real `viik serve`: its first load time
on loopback, one solve from the page, and a screenshot for the docs.

Run: ``python -m bench.ui_page [--scene env-3] [--screenshot docs/ui.png] [--json docs/bench/ui-page.json]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from viik.server_process import ServerProcess


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="env-3")
    parser.add_argument("--screenshot", default=None)
    parser.add_argument("--inspection", default=None, help="also save the page's inspector picture here")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    from viik.cli import main as viik

    folder = Path(tempfile.mkdtemp(prefix="viik-ui-"))
    viik(["scenes", "render", args.scene, "--out", str(folder)])
    meta = json.loads((folder / "views.json").read_text())
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1100,1750",
                 "--disable-background-networking", "--disable-component-update"):
        options.add_argument(flag)
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
        try:
            loads = []
            for _ in range(5):
                driver.get(f"{server.url}/ui")
                WebDriverWait(driver, 30).until(lambda d: d.find_element(By.ID, "model").text.startswith("model: v"))
                timing = driver.execute_script("const t = performance.getEntriesByType('navigation')[0];"
                                               "return [t.duration, t.loadEventEnd];")
                loads.append(timing[0])
            driver.find_element(By.ID, "views").send_keys("\n".join(str(folder / f) for f in meta["views"].values()))
            driver.find_element(By.ID, "joints").clear()
            driver.find_element(By.ID, "joints").send_keys(" ".join(map(str, meta["robot_configuration"])))
            Select(driver.find_element(By.ID, "scene")).select_by_value(args.scene)
            t0 = time.perf_counter()
            driver.find_element(By.ID, "solve").click()
            WebDriverWait(driver, 60).until(lambda d: d.find_element(By.ID, "results").is_displayed())
            solve_s = time.perf_counter() - t0
            summary = driver.find_element(By.ID, "summary").text
            if args.screenshot:
                driver.save_screenshot(args.screenshot)
            if args.inspection:
                import base64

                src = driver.find_element(By.ID, "picture").get_attribute("src")
                Path(args.inspection).write_bytes(base64.b64decode(src.split(",", 1)[1]))
        finally:
            driver.quit()
    shutil.rmtree(folder, ignore_errors=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"date": time.strftime("%Y-%m-%d"), "commit": commit, "page_load_ms": loads,
              "page_load_ms_median": sorted(loads)[len(loads) // 2], "solve_from_page_s": solve_s, "summary": summary}
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
