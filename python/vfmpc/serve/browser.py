"""Drive the page in headless Chromium (the browser test and the README's screenshot).

Needs the ``dev`` extra (selenium) and Debian's ``chromium`` and ``chromium-driver``
(``make browser-deps`` installs them). The screenshot of the README::

    python -m vfmpc.serve.browser --out docs/img/serve.png

starts ``vfmpc serve`` on a free port, clicks a task's pixel and goal, runs ``visual_mpc`` with
the shipped checkpoint for a few steps and saves the page, shrunk to a small palette PNG.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["start_server", "chromium", "run_on_page", "save_screenshot", "console_errors"]

FINISHED = ("done", "failed", "stopped")


def start_server(*args: str, timeout: float = 120.0) -> tuple[subprocess.Popen, str]:
    """``vfmpc serve --port 0 ARGS`` in a child process; returns it and the page's URL (the
    line the command prints once it listens)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "vfmpc.cli", "serve", "--port", "0", *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        match = re.search(r"(http://\S+/)", line)
        if match:
            return proc, match.group(1)
    proc.kill()
    raise RuntimeError("vfmpc serve did not print its URL:\n" + "".join(seen))


def chromium(width: int = 1500, height: int = 1120) -> Any:
    """A headless Chromium through the system's chromedriver."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if binary is None or driver is None:
        raise RuntimeError(
            "browser: chromium and chromedriver are not installed; run `make browser-deps` "
            "(as root: apt-get install chromium chromium-driver)"
        )
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # console errors, for console_errors()
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                 f"--window-size={width},{height}", "--hide-scrollbars", "--force-device-scale-factor=1"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(executable_path=driver), options=options)


def console_errors(driver: Any) -> list[str]:
    """The page's console errors since the last call (a failed request is one)."""
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]


# Notes what the page sends: the body of every POST and the most episode-state polls in
# flight at once (the page should keep it to one).
_WATCH_FETCH = r"""
window.vfmpcSent = []; window.vfmpcPolls = {now: 0, most: 0};
const plainFetch = window.fetch;
window.fetch = async (url, options) => {
  const poll = /^\/api\/episodes\/[0-9a-f]+$/.test(url) && (!options || options.method === "GET");
  if (options && options.method === "POST") window.vfmpcSent.push({url, body: options.body ?? null});
  if (poll) { window.vfmpcPolls.now++; window.vfmpcPolls.most = Math.max(window.vfmpcPolls.most, window.vfmpcPolls.now); }
  try { return await plainFetch(url, options); } finally { if (poll) window.vfmpcPolls.now--; }
};
"""


def _click_pixel(driver: Any, pixel: Sequence[float], image_size: int) -> None:
    """Click the centre of image pixel (row, col) on the page's overlay."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "overlay")
    width, height = canvas.size["width"], canvas.size["height"]
    row, col = (int(round(v)) for v in pixel)
    # Selenium 4 offsets are from the element's centre.
    dx = (col + 0.5) * width / image_size - width / 2
    dy = (row + 0.5) * height / image_size - height / 2
    ActionChains(driver).move_to_element_with_offset(canvas, int(round(dx)), int(round(dy))).click().perform()


def run_on_page(
    driver: Any,
    url: str,
    scene: str,
    pixels: Sequence[Sequence[float]],
    goals: Sequence[Sequence[float]],
    method: str,
    steps: int | None,
    image_size: int = 64,
    timeout: float = 300.0,
) -> dict[str, Any]:
    """Load the page, choose ``scene``, click ``pixels`` then ``goals``, choose ``method`` and
    ``steps`` (None: an empty box), press Run and wait for the end; returns what the page
    shows: the status, the distances of its step table, the hint and error lines; and what
    it sent: the POST bodies (``sent``) and the most polls it had in flight at once."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.select import Select
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(url)
    wait = WebDriverWait(driver, 60)
    wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-ready") == "true")
    Select(driver.find_element(By.ID, "scene")).select_by_value(scene)
    wait.until(lambda d: d.execute_script("const i = document.getElementById('scene-image'); return i.complete && i.naturalWidth > 0"))
    Select(driver.find_element(By.ID, "points")).select_by_value(str(len(pixels)))
    for point in [*pixels, *goals]:
        _click_pixel(driver, point, image_size)
    Select(driver.find_element(By.ID, "method")).select_by_value(method)
    box = driver.find_element(By.ID, "steps")
    box.clear()
    if steps is not None:
        box.send_keys(str(steps))
    hint = driver.find_element(By.ID, "hint").text
    driver.execute_script(_WATCH_FETCH)
    driver.find_element(By.ID, "run").click()
    WebDriverWait(driver, timeout).until(
        lambda d: d.find_element(By.ID, "status").get_attribute("data-status") in FINISHED
        or d.find_element(By.ID, "error").text
    )
    # The last poll has drawn its frame once the picture has loaded.
    WebDriverWait(driver, 30).until(ec.visibility_of_element_located((By.ID, "frame")))
    WebDriverWait(driver, 30).until(lambda d: d.execute_script("return document.getElementById('frame').complete"))
    rows = driver.find_elements(By.CSS_SELECTOR, "#steps-table tbody tr")
    return {
        "status": driver.find_element(By.ID, "status").get_attribute("data-status"),
        "distances": [float(r.get_attribute("data-distance")) for r in rows],
        "shown_distance": driver.find_element(By.ID, "distance").text,
        "hint": hint,
        "error": driver.find_element(By.ID, "error").text,
        "sent": driver.execute_script("return window.vfmpcSent"),
        "most_polls": driver.execute_script("return window.vfmpcPolls.most"),
    }


def save_screenshot(driver: Any, path: str | Path, width: int | None = None, colours: int = 0) -> Path:
    """The page as a PNG, optionally shrunk to ``width`` and to a palette of ``colours``."""
    import io

    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    if width is not None and image.width > width:
        image = image.resize((width, round(image.height * width / image.width)), Image.LANCZOS)
    if colours:
        image = image.quantize(colours, method=Image.Quantize.FASTOCTREE)  # keeps the small markers red and green
    image.save(path, optimize=True)
    return path


def main(argv: list[str] | None = None) -> int:
    import json
    import urllib.request

    parser = argparse.ArgumentParser(prog="python -m vfmpc.serve.browser", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="docs/img/serve.png")
    parser.add_argument("--scene", default="push00")
    parser.add_argument("--method", default="visual_mpc")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--width", type=int, default=1100, help="shrink the screenshot to this width")
    parser.add_argument("--colours", type=int, default=256, help="palette size (0: full colour)")
    args = parser.parse_args(argv)
    proc, url = start_server()
    driver = None
    try:
        with urllib.request.urlopen(url + "api/scenes") as response:
            scene = next(s for s in json.load(response) if s["name"] == args.scene)
        driver = chromium()
        shown = run_on_page(driver, url, args.scene, scene["pixels"], scene["goals"], args.method, args.steps)
        print(f"{args.method} on {args.scene}: {shown['status']}, distances {shown['distances']}")
        print(f"screenshot: {save_screenshot(driver, args.out, args.width, args.colours)}")
    finally:
        if driver is not None:
            driver.quit()
        proc.terminate()
        proc.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
