"""The point-and-click page in a real browser: ``vfmpc serve`` in a child process, headless
Chromium (Debian's chromium and chromium-driver, which ``make browser-deps`` installs) driven
by selenium. It clicks a task's pixel and its goal on the image, runs ``servo`` for 3 steps and
reads the distances the page shows; the screenshot goes to results/serve_browser.png. It also
checks what the page sends (JSON with its Origin, no steps for an empty box, one poll at a
time) and that the console shows no error (no 404 for a favicon)."""
from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import pytest

from vfmpc.serve.browser import chromium, console_errors, run_on_page, save_screenshot, start_server

RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.fixture(scope="module")
def server():
    proc, url = start_server("--tasks", "default")
    yield url
    proc.terminate()
    proc.wait(30)


@pytest.fixture(scope="module")
def browser():
    driver = chromium()
    yield driver
    driver.quit()


def test_clicking_a_pixel_and_its_goal_and_running_servo_brings_the_pixel_closer(server, browser):
    with urllib.request.urlopen(server + "api/scenes") as response:
        scene = json.load(response)[0]
    shown = run_on_page(browser, server, scene["name"], scene["pixels"], scene["goals"], "servo", 3)
    path = save_screenshot(browser, RESULTS / "serve_browser.png")
    assert shown["error"] == ""
    assert shown["status"] == "done"
    assert shown["hint"].startswith("Ready")  # the page took both clicks
    distances = shown["distances"]
    assert len(distances) == 4  # the start and 3 steps
    assert distances[-1] < distances[0] - 1.0, distances
    assert shown["shown_distance"] == f"{distances[-1]:.2f} px"
    assert path.stat().st_size > 10_000
    (sent,) = shown["sent"]  # the page's POST passed the server's cross-site checks
    assert sent["url"] == "/api/episodes" and json.loads(sent["body"])["steps"] == 3
    assert shown["most_polls"] == 1
    assert console_errors(browser) == []


def test_an_empty_steps_box_runs_the_scene_s_own_length(server, browser):
    with urllib.request.urlopen(server + "api/scenes") as response:
        scene = json.load(response)[1]
    shown = run_on_page(browser, server, scene["name"], scene["pixels"], scene["goals"], "initial", None)
    assert shown["error"] == "" and shown["status"] == "done"
    (sent,) = shown["sent"]
    assert "steps" not in json.loads(sent["body"])
    assert len(shown["distances"]) == scene["steps"] + 1
    assert shown["most_polls"] == 1
    assert console_errors(browser) == []
