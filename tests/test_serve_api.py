"""``vfmpc serve``'s JSON API against a real uvicorn server in this process: scenes, a clicked
episode end to end, every bad input, unknown ids, the bounded queue, stopping, a failing
episode, a burst of requests, and an event loop that answers while the planner works."""
from __future__ import annotations

import io
import json
import re
import socket
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import pytest
import uvicorn

from vfmpc.eval.tasks import load_tasks

SUITE = load_tasks("default")


class SlowFailingModel:
    """A stand-in video model: the controller accepts it; planning with it sleeps, then fails."""

    image_size = 64
    action_dim = 2

    def __init__(self, sleep_s: float = 0.0):
        self.sleep_s = sleep_s

    def predict_flows(self, images, states, actions):
        time.sleep(self.sleep_s)
        raise RuntimeError("the stand-in model cannot predict")


class StillModel:
    """A stand-in video model that predicts nothing moves (an identity kernel, one mask),
    sleeping ``sleep_s`` per call and counting its calls."""

    image_size = 64
    action_dim = 2

    def __init__(self, sleep_s: float = 0.0):
        self.sleep_s = sleep_s
        self.calls = 0

    def predict_flows(self, images, states, actions):
        from types import SimpleNamespace

        self.calls += 1
        time.sleep(self.sleep_s)
        m, h, size = actions.shape[0], actions.shape[1], self.image_size
        kernels = np.zeros((m, h, 1, 5, 5), np.float32)
        kernels[..., 2, 2] = 1.0
        masks = np.zeros((m, h, 2, size, size), np.float32)
        masks[:, :, 0] = 1.0
        return SimpleNamespace(images=np.zeros((m, h, size, size, 3), np.float32),
                               states=np.zeros((m, h, 2), np.float32), kernels=kernels, masks=masks)


@contextmanager
def serving(sleep_s: float = 0.0, load=None, **app_options):
    """The app on a free port of 127.0.0.1, served by uvicorn on a thread; yields a client
    and the app. ``load`` gives the video model (default: a ``SlowFailingModel``)."""
    from vfmpc.serve.app import create_app

    app = create_app(SUITE, load or (lambda: SlowFailingModel(sleep_s)), **app_options)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    try:
        yield Client(f"http://127.0.0.1:{sock.getsockname()[1]}"), app
    finally:
        server.should_exit = True
        thread.join(60)
        sock.close()


class Client:
    def __init__(self, base: str):
        self.base = base

    def call(self, method: str, path: str, body=None, raw: bytes | None = None, headers: dict | None = None):
        """(status, decoded JSON or bytes); ``headers`` replace the default Content-Type."""
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        headers = {"Content-Type": "application/json"} if headers is None else headers
        request = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                status, content, kind = response.status, response.read(), response.headers.get("Content-Type", "")
        except urllib.error.HTTPError as err:
            status, content, kind = err.code, err.read(), err.headers.get("Content-Type", "")
        return status, (json.loads(content) if kind.startswith("application/json") else content)

    def get(self, path):
        return self.call("GET", path)

    def post(self, path, body=None, raw=None, headers=None):
        return self.call("POST", path, body, raw, headers)

    def wait(self, episode_id: str, until=("done", "failed", "stopped"), timeout: float = 120.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status, state = self.get(f"/api/episodes/{episode_id}")
            assert status == 200, state
            if state["status"] in until:
                return state
            time.sleep(0.05)
        raise AssertionError(f"episode {episode_id} still {state['status']} after {timeout} s")


def decode_png(data: bytes) -> np.ndarray:
    import imageio.v2 as imageio

    return np.asarray(imageio.imread(io.BytesIO(data)))


@pytest.fixture(scope="module")
def client():
    with serving(queue_size=4) as (c, app):
        c.app = app
        yield c


@pytest.fixture(scope="module")
def first_frames():
    """Each task's first frame and pixels/goals, straight from the simulator."""
    from vfmpc.sim import PushEnv

    env = PushEnv(image_size=SUITE.image_size)
    out = {}
    for task in SUITE.tasks:
        env.reset(seed=task.seed, options={"scene": task.scene()})
        start, goals = task.resolve(env, SUITE.image_size)
        out[task.name] = (env.render_camera(SUITE.image_size), start, goals, env.render_segmentation(SUITE.image_size))
    env.close()
    return out


def rounded(pixels) -> list[list[int]]:
    return [[int(round(v)) for v in p] for p in pixels]


# -- scenes ------------------------------------------------------------------------------------
def test_scenes_list_the_suite_tasks_with_their_first_frame_pixels(client, first_frames):
    status, scenes = client.get("/api/scenes")
    assert status == 200
    assert [s["name"] for s in scenes] == [t.name for t in SUITE.tasks]
    for scene in scenes:
        image, start, goals, _ = first_frames[scene["name"]]
        np.testing.assert_allclose(scene["pixels"], start, atol=1e-3)
        np.testing.assert_allclose(scene["goals"], goals, atol=1e-3)
    status, png = client.get("/api/scenes/push03/image.png")
    assert status == 200
    np.testing.assert_array_equal(decode_png(png)[..., :3], first_frames["push03"][0])


def test_a_random_scene_is_the_same_for_the_same_seed_and_differs_across_seeds(client):
    a = decode_png(client.get("/api/scenes/random-novel-3/image.png")[1])
    b = decode_png(client.get("/api/scenes/random-novel-3/image.png")[1])
    c = decode_png(client.get("/api/scenes/random-novel-4/image.png")[1])
    assert a.shape[:2] == (64, 64)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# -- an episode ----------------------------------------------------------------------------------
def test_a_clicked_servo_episode_runs_and_shows_frames_json_and_gif(client, first_frames):
    _, start, goals, _ = first_frames["push00"]
    pixels, targets = rounded(start), rounded(goals)
    status, created = client.post("/api/episodes", {"scene": "push00", "pixels": pixels, "goals": targets,
                                                    "method": "servo", "steps": 3})
    assert status == 201, created
    state = client.wait(created["id"])
    assert state["status"] == "done", state["error"]
    assert state["step"] == 3 and len(state["distance_per_step"]) == 4 and len(state["actions"]) == 3
    # The clicked pixel became a point on the object that projects where the click was.
    np.testing.assert_allclose(state["truth"][0], pixels, atol=0.5)
    assert state["goals"] == targets
    assert state["distance_per_step"][-1] < state["distance_per_step"][0]
    assert len(state["timings"]) == 3 and all(t["step_wall_s"] > 0 for t in state["timings"])
    status, record = client.get(f"/api/episodes/{created['id']}/episode.json")
    assert status == 200 and record["task"]["goals"] == [{"pixel": [float(v) for v in g]} for g in targets]
    # The live distances are the evaluation's own record of the episode.
    np.testing.assert_allclose(state["distance_per_step"], record["record"]["distance_per_step"], atol=1e-3)
    frame = decode_png(client.get(f"/api/episodes/{created['id']}/frames/3.png?scale=4")[1])
    assert frame.shape == (256, 256, 3)
    status, gif = client.get(f"/api/episodes/{created['id']}/episode.gif")
    import imageio.v2 as imageio

    assert status == 200 and len(imageio.mimread(io.BytesIO(gif))) == 4
    status, error = client.get(f"/api/episodes/{created['id']}/predicted/0.png")
    assert status == 404 and error["error"].startswith("t:")


def test_a_task_dict_scene_keeps_its_own_points(client, first_frames):
    task = SUITE.tasks[1].to_dict()
    status, created = client.post("/api/episodes", {"scene": task, "method": "initial", "steps": 2})
    assert status == 201, created
    state = client.wait(created["id"])
    assert state["status"] == "done"
    _, start, goals, _ = first_frames[task["name"]]
    np.testing.assert_allclose(state["truth"][0], start, atol=1e-3)
    np.testing.assert_allclose(state["goals"], goals, atol=1e-3)


def table_pixel(segmentation) -> list[int]:
    rows, cols = np.nonzero(segmentation < 0)
    return [int(rows[len(rows) // 2]), int(cols[len(cols) // 2])]


# -- bad input -----------------------------------------------------------------------------------
GOOD = {"scene": "push00", "pixels": [[28, 28]], "goals": [[27, 32]], "method": "servo", "steps": 1}
BAD = [
    ({**GOOD, "pixels": [[64, 3]]}, "pixels[0]:"),
    ({**GOOD, "pixels": [[3, -1]]}, "pixels[0]:"),
    ({**GOOD, "goals": [[10, 70.5]]}, "goals[0]:"),
    ({**GOOD, "pixels": [[28, "x"]]}, "pixels[0]:"),
    ({**GOOD, "goals": [[27, 32], [20, 20]]}, "goals:"),
    ({**GOOD, "goals": []}, "goals:"),
    ({k: v for k, v in GOOD.items() if k != "goals"}, "goals:"),
    ({k: v for k, v in GOOD.items() if k != "pixels"}, "pixels:"),
    ({**GOOD, "pixels": [[28, 28]] * 3, "goals": [[27, 32]] * 3}, "pixels:"),
    ({**GOOD, "method": "teleport"}, "method:"),
    ({k: v for k, v in GOOD.items() if k != "method"}, "method:"),
    ({**GOOD, "options": {"tracker": "magic"}}, "options:"),
    ({**GOOD, "options": {"cost": "distance"}}, "options:"),  # servo takes no cost
    ({**GOOD, "method": "visual_mpc", "options": {"colour": 1}}, "options:"),
    ({**GOOD, "method": "visual_mpc", "options": {"cost": {"a": 1}}}, "options.cost:"),
    ({**GOOD, "method": "visual_mpc", "options": {"elites": 50}}, "options:"),
    ({**GOOD, "method": "visual_mpc", "options": {"step_weights": [1, 2]}}, "options:"),
    ({**GOOD, "method": "visual_mpc", "options": {"cost": "distance", "goal_sigma": 1}}, "options:"),
    ({**GOOD, "options": [1, 2]}, "options:"),
    ({**GOOD, "steps": 0}, "steps:"),
    ({**GOOD, "steps": "ten"}, "steps:"),
    ({**GOOD, "steps": 10_000}, "steps:"),
    ({**GOOD, "seed": -1}, "seed:"),
    ({**GOOD, "colour": "red"}, "colour:"),
    ({k: v for k, v in GOOD.items() if k != "scene"}, "scene:"),
    ({**GOOD, "scene": "push99"}, "scene:"),
    ({**GOOD, "scene": "random-plastic-3"}, "scene:"),
    ({**GOOD, "scene": 7}, "scene:"),
    ({**GOOD, "scene": {"robot": 1, "pusher": [0, 0], "objects": [{"shape": "box"}]}}, "scene.objects[0]"),
    ({"scene": "random-novel-3", "method": "servo"}, "pixels:"),
    ([GOOD], "body:"),
    # Only null or a missing field means "no options".
    ({**GOOD, "options": []}, "options:"),
    ({**GOOD, "options": ""}, "options:"),
    ({**GOOD, "options": False}, "options:"),
    ({**GOOD, "options": 0}, "options:"),
    # A task dict's own steps are held to the same limit as the request's.
    ({"scene": {**SUITE.tasks[1].to_dict(), "steps": 100_000}, "method": "initial"}, "scene.steps:"),
    # The server's ceilings on the planner (SCHEDULE_LIMITS, PLAN_BUDGET).
    ({**GOOD, "method": "visual_mpc", "options": {"horizon": 11}}, "options.horizon:"),
    ({**GOOD, "method": "oracle_mpc", "options": {"horizon": 50}}, "options.horizon:"),
    ({**GOOD, "method": "oracle_mpc", "options": {"first_samples": 201}}, "options.first_samples:"),
    ({**GOOD, "method": "visual_mpc", "options": {"replan_samples": 1000}}, "options.replan_samples:"),
    ({**GOOD, "method": "visual_mpc", "options": {"first_iterations": 11}}, "options.first_iterations:"),
    ({**GOOD, "method": "oracle_mpc", "options": {"replan_iterations": 11}}, "options.replan_iterations:"),
    ({**GOOD, "method": "oracle_mpc", "options": {"first_iterations": 10, "first_samples": 41}}, "options: first_iterations x"),
    ({**GOOD, "method": "visual_mpc", "options": {"replan_iterations": 10, "replan_samples": 41}}, "options: replan_iterations x"),
]


@pytest.mark.parametrize("body,field", BAD, ids=[f"{i}-{f}" for i, (_, f) in enumerate(BAD)])
def test_bad_input_is_a_400_naming_the_field(client, body, field):
    status, answer = client.post("/api/episodes", body)
    assert status == 400, answer
    assert answer["error"].startswith(field), answer["error"]


# What the client sent, quoted as JSON (never True, None, NoneType or '3').
MESSAGES = [
    ({**GOOD, "steps": True}, "steps: expected an integer in [1, 100], got true"),
    ({**GOOD, "steps": "3"}, 'steps: expected an integer in [1, 100], got "3"'),
    ({**GOOD, "scene": None}, "scene: expected a scene name or a task dict, got null"),
    ({**GOOD, "method": None}, "method: unknown method null;"),
    ({**GOOD, "pixels": [[True, 3]]}, "pixels[0]: expected [row, col] (two finite numbers), got [true, 3]"),
    ({**GOOD, "options": False}, "options: expected an object of option: value (or null), got false"),
    ({**GOOD, "options": []}, "options: expected an object of option: value (or null), got []"),
    ({**GOOD, "method": "visual_mpc", "options": {"cost": None}}, "options.cost: expected a number, true/false, a word or a list of numbers, got null"),
    ([GOOD], "body: expected a JSON object, got array"),
    ("push00", "body: expected a JSON object, got string"),
    (None, "body: expected a JSON object, got null"),
]


@pytest.mark.parametrize("body,message", MESSAGES, ids=[m.split(":")[0] + str(i) for i, (_, m) in enumerate(MESSAGES)])
def test_error_messages_quote_the_json_the_client_sent(client, body, message):
    status, answer = client.post("/api/episodes", raw=json.dumps(body).encode())
    assert status == 400 and answer["error"].startswith(message), answer
    for python in ("True", "False", "None", "'"):
        assert python not in answer["error"], answer["error"]


def test_a_query_value_is_quoted_as_json(client):
    _, created = client.post("/api/episodes", {**GOOD, "method": "initial"})
    client.wait(created["id"])
    status, answer = client.get(f"/api/episodes/{created['id']}/frames/0.png?scale=x")
    assert status == 400 and answer["error"] == 'scale: expected an integer in [1, 16], got "x"'
    status, answer = client.get("/api/episodes/nope")
    assert status == 404 and answer["error"] == 'id: no episode "nope"'


def test_null_steps_and_options_mean_the_defaults(client):
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial", "steps": None, "options": None})
    assert status == 201, created
    state = client.wait(created["id"])
    assert state["status"] == "done" and state["steps"] == state["step"] == SUITE.tasks[0].steps


def test_a_task_dict_with_too_many_steps_runs_with_a_smaller_steps(client):
    scene = {**SUITE.tasks[1].to_dict(), "steps": 100_000}
    status, answer = client.post("/api/episodes", {"scene": scene, "method": "initial"})
    assert status == 400 and answer["error"].startswith("scene.steps: at most 100 steps"), answer
    status, created = client.post("/api/episodes", {"scene": scene, "method": "initial", "steps": 2})
    assert status == 201, created
    assert client.wait(created["id"])["step"] == 2


def test_a_suite_task_longer_than_the_step_limit_needs_a_smaller_steps():
    from dataclasses import replace

    from vfmpc.eval.tasks import TaskSuite
    from vfmpc.serve.errors import BadInput
    from vfmpc.serve.scenes import SceneCatalog

    long = replace(SUITE.tasks[0], steps=500)
    catalog = SceneCatalog(TaskSuite("long", SUITE.image_size, (long,)))
    with pytest.raises(BadInput, match=r"^steps: at most 100 steps"):
        catalog.episode_task(long.name, None, None, None)
    assert catalog.episode_task(long.name, None, None, 7).steps == 7


def test_the_planner_ceilings_are_published_and_the_largest_allowed_plan_is_accepted(client):
    _, config = client.get("/api/config")
    limits, budget = config["schedule_limits"], config["plan_budget"]
    assert limits["horizon"] == 10 and limits["first_samples"] == 200 and budget == 1200
    options = {"horizon": limits["horizon"], "first_samples": 40, "first_iterations": 3,
               "replan_samples": 240, "replan_iterations": 1}
    status, answer = client.post("/api/episodes", {**GOOD, "method": "visual_mpc", "options": options})
    assert status == 400 and answer["error"].startswith("options.replan_samples: at most 200"), answer
    options["replan_samples"] = 121
    status, answer = client.post("/api/episodes", {**GOOD, "method": "visual_mpc", "options": options})
    assert status == 400 and answer["error"].startswith("options: replan_iterations x replan_samples x horizon = 1 x 121 x 10 = 1210"), answer
    options["replan_samples"] = 120
    status, created = client.post("/api/episodes", {**GOOD, "method": "visual_mpc", "options": options})
    assert status == 201, created  # 3 x 40 x 10 and 1 x 120 x 10: the budget, 1200, each
    assert client.wait(created["id"])["status"] == "failed"  # the stand-in model cannot predict


def test_a_designated_pixel_off_every_object_is_a_400(client, first_frames):
    pixel = table_pixel(first_frames["push00"][3])
    status, answer = client.post("/api/episodes", {**GOOD, "pixels": [pixel]})
    assert status == 400 and answer["error"].startswith("pixels[0]:") and "not on an object" in answer["error"]


@pytest.mark.parametrize("raw", [b"{not json", b"", b"\xff\xfe", b"[" * 100_000, b" " * 1_000_001])
def test_a_malformed_body_is_a_400(client, raw):
    status, answer = client.post("/api/episodes", raw=raw)
    assert status == 400 and answer["error"].startswith("body:"), answer


def test_bad_query_values_are_400(client):
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial"})
    client.wait(created["id"])
    for path in ("frames/0.png?scale=0", "frames/0.png?scale=x", "predicted/0.png?panel=9999"):
        status, answer = client.get(f"/api/episodes/{created['id']}/{path}")
        assert status == 400, (path, answer)


def test_unknown_ids_and_paths_are_404(client):
    for path in ("/api/episodes/nope", "/api/episodes/nope/frames/0.png", "/api/episodes/nope/predicted/0.png",
                 "/api/episodes/nope/episode.json", "/api/episodes/nope/episode.gif", "/api/scenes/nope/image.png",
                 "/api/nothing"):
        status, answer = client.get(path)
        assert status == 404 and "error" in answer, (path, answer)
    status, answer = client.post("/api/episodes/nope/stop")
    assert status == 404 and answer["error"].startswith("id:")
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial"})
    client.wait(created["id"])
    status, answer = client.get(f"/api/episodes/{created['id']}/frames/2.png")
    assert status == 404 and answer["error"].startswith("t:")
    assert client.get("/api/config")[0] == 200  # still up after all of it


# -- cross-site protection ------------------------------------------------------------------------
def test_a_post_from_a_foreign_origin_is_a_403_and_same_origin_or_none_is_served(client):
    host = client.base.removeprefix("http://")
    json_type = {"Content-Type": "application/json"}
    for origin in ("http://evil.example", "null", f"https://{host}", "http://localhost:1"):
        status, answer = client.post("/api/episodes", {**GOOD, "method": "initial"}, headers={**json_type, "Origin": origin})
        assert status == 403 and answer["error"].startswith("origin:"), (origin, answer)
        status, answer = client.post("/api/episodes/nope/stop", headers={**json_type, "Origin": origin})
        assert status == 403, (origin, answer)
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial"}, headers={**json_type, "Origin": client.base})
    assert status == 201, created
    client.wait(created["id"])
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial"}, headers=json_type)  # no Origin: curl
    assert status == 201, created
    client.wait(created["id"])


@pytest.mark.parametrize("kind", [None, "text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"])
def test_a_post_that_is_not_declared_json_is_a_415(client, kind):
    headers = {} if kind is None else {"Content-Type": kind}
    status, answer = client.post("/api/episodes", {**GOOD, "method": "initial"}, headers=headers)
    assert status == 415 and answer["error"].startswith("content-type:"), answer
    status, answer = client.post("/api/episodes/nope/stop", headers=headers)
    assert status == 415, answer


def test_a_json_content_type_with_parameters_is_accepted(client):
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial"},
                                  headers={"Content-Type": "Application/JSON; charset=utf-8"})
    assert status == 201, created
    client.wait(created["id"])


def test_a_foreign_host_header_is_a_403_against_dns_rebinding(client):
    port = client.base.rpartition(":")[2]
    for host in (f"evil.example:{port}", "evil.example", f"127.0.0.1.evil.example:{port}", f"localhost.:{port}x"):
        for method, path in (("GET", "/"), ("GET", "/api/config"), ("GET", "/api/scenes/push00/image.png"), ("POST", "/api/episodes")):
            headers = {"Host": host, "Content-Type": "application/json"}
            status, answer = client.call(method, path, {**GOOD, "method": "initial"}, headers=headers)
            assert status == 403 and answer["error"].startswith("host:"), (host, path, answer)
    for host in (f"localhost:{port}", f"LOCALHOST:{port}", f"127.0.0.1:{port}", f"[::1]:{port}", "localhost"):
        status, _ = client.call("GET", "/api/config", headers={"Host": host})
        assert status == 200, host


def test_the_host_check_of_each_kind_of_bind():
    from vfmpc.serve.guard import CrossSiteGuard, host_name

    assert host_name("[::1]:8765") == "::1" and host_name("LocalHost.:80") == "localhost" and host_name("::1") == "::1"
    local = CrossSiteGuard(None, "127.0.0.1")
    assert local.host_allowed("127.0.0.1:8765") and local.host_allowed("localhost")
    assert not local.host_allowed("192.168.1.5:8765") and not local.host_allowed("evil.example")
    lan = CrossSiteGuard(None, "192.168.1.5", allowed_hosts=["robot.lab"])
    assert lan.host_allowed("192.168.1.5:8765") and lan.host_allowed("robot.lab:8765") and lan.host_allowed("localhost")
    assert not lan.host_allowed("10.0.0.1") and not lan.host_allowed("evil.example")
    anywhere = CrossSiteGuard(None, "0.0.0.0")
    # Bound to every interface: any address (a rebinding attack carries a name), not any name.
    assert anywhere.host_allowed("10.0.0.1:8765") and anywhere.host_allowed("[fe80::1]:8765")
    assert not anywhere.host_allowed("evil.example:8765")


def test_the_page_has_an_icon_and_no_request_of_the_browser_is_a_404(client):
    status, page = client.get("/")
    assert status == 200 and b'rel="icon" href="/static/favicon.svg"' in page
    for path in ("/static/favicon.svg", "/favicon.ico"):
        with urllib.request.urlopen(client.base + path) as response:
            assert response.status == 200 and response.headers["Content-Type"].startswith("image/svg+xml")
            assert response.read().startswith(b"<svg")


# -- NaN safety -------------------------------------------------------------------------------------
def test_a_tracker_that_reports_nan_does_not_break_the_episode_views(client, monkeypatch):
    import vfmpc.eval.episode as episode_module

    class LostTracker(episode_module.FlowTracker):
        """The measurement tracker, losing its pixel after the first frame."""

        def update(self, frame):
            super().update(frame)
            return np.array([[np.nan, np.inf]])

    monkeypatch.setattr(episode_module, "FlowTracker", LostTracker)
    status, created = client.post("/api/episodes", {**GOOD, "method": "initial", "steps": 2})
    assert status == 201, created
    state = client.wait(created["id"])
    assert state["status"] == "done", state["error"]
    assert state["tracked"][1:] == [[[None, None]], [[None, None]]]
    assert all(isinstance(d, float) for d in state["distance_per_step"])  # the truth stays finite
    status, download = client.get(f"/api/episodes/{created['id']}/episode.json")
    assert status == 200 and download["record"]["final_flow"] is None
    assert download["record"]["tracking_error_per_step"] == [None, None]
    assert decode_png(client.get(f"/api/episodes/{created['id']}/frames/2.png")[1]).shape == (512, 512, 3)
    assert client.get(f"/api/episodes/{created['id']}/episode.gif")[0] == 200


# -- the queue -------------------------------------------------------------------------------------
def test_the_queue_is_bounded_and_a_stopped_episode_frees_its_slot():
    with serving(queue_size=2, start_worker=False) as (c, _):
        ids = []
        for _ in range(2):
            status, created = c.post("/api/episodes", GOOD)
            assert status == 201
            ids.append(created["id"])
        status, answer = c.post("/api/episodes", GOOD)
        assert status == 429 and answer["error"].startswith("queue:")
        assert c.get(f"/api/episodes/{ids[1]}")[1]["queue_position"] == 1
        status, stopped = c.post(f"/api/episodes/{ids[0]}/stop")
        assert status == 200 and stopped["status"] == "stopped"
        assert c.get(f"/api/episodes/{ids[1]}")[1]["queue_position"] == 0
        assert c.post("/api/episodes", GOOD)[0] == 201


def test_stopping_a_running_episode_ends_it_and_the_next_one_runs(client):
    status, long_one = client.post("/api/episodes", {**GOOD, "steps": 100})
    assert status == 201
    client.wait(long_one["id"], until=("running",))
    while client.get(f"/api/episodes/{long_one['id']}")[1]["step"] < 1:
        time.sleep(0.05)
    assert client.post(f"/api/episodes/{long_one['id']}/stop")[0] == 200
    state = client.wait(long_one["id"], timeout=30)
    assert state["status"] == "stopped" and 1 <= state["step"] < 100
    assert client.get(f"/api/episodes/{long_one['id']}/episode.gif")[0] == 200
    _, next_one = client.post("/api/episodes", GOOD)
    assert client.wait(next_one["id"])["status"] == "done"


def test_a_stop_during_a_visual_mpc_plan_acts_before_the_next_cem_iteration():
    model = StillModel(sleep_s=0.3)
    with serving(load=lambda: model) as (c, app):
        body = {**GOOD, "method": "visual_mpc", "steps": 2, "options": {"first_iterations": 10}}
        status, created = c.post("/api/episodes", body)
        assert status == 201, created
        deadline = time.monotonic() + 60
        while model.calls < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        called = model.calls
        assert c.post(f"/api/episodes/{created['id']}/stop")[0] == 200
        state = c.wait(created["id"], timeout=30)
        assert state["status"] == "stopped" and state["step"] == 0
        # The model call under way when the stop came was the last: not the step's 10.
        assert model.calls == called < 10
        assert app.state.runner.get(created["id"]).controller.timings == []  # its first plan never finished


def test_a_stop_during_an_oracle_mpc_plan_acts_within_the_plan(client):
    # 10 x 40 x 3 = 1200 simulated actions: seconds of planning before the first step.
    body = {**GOOD, "method": "oracle_mpc", "steps": 2,
            "options": {"first_iterations": 10, "first_samples": 40, "horizon": 3}}
    status, created = client.post("/api/episodes", body)
    assert status == 201, created
    client.wait(created["id"], until=("running",))
    assert client.post(f"/api/episodes/{created['id']}/stop")[0] == 200
    state = client.wait(created["id"], timeout=30)
    assert state["status"] == "stopped" and state["step"] == 0
    # Without a stop inside the plan, its first plan would have finished before the step.
    episode = client.app.state.runner.get(created["id"])
    assert episode.controller is not None and episode.controller.timings == []


def test_an_unreadable_checkpoint_is_a_one_line_503(tmp_path):
    from vfmpc.model import load_predictor

    path = tmp_path / "garbage.pt"
    path.write_bytes(b"this is not a checkpoint\n" * 10)
    with serving(load=lambda: load_predictor(str(path)), checkpoint=str(path)) as (c, _):
        status, answer = c.post("/api/episodes", {**GOOD, "method": "visual_mpc"})
        assert status == 503, answer
        message = answer["error"]
        assert "\n" not in message and len(message) < 200, message
        assert re.fullmatch(rf"checkpoint: cannot load '{re.escape(str(path))}': not a readable checkpoint \([^()]+\)", message), message
        assert c.post("/api/episodes", GOOD)[0] == 201  # the server goes on


def test_a_failing_episode_is_reported_frees_its_slot_and_the_worker_goes_on():
    with serving(queue_size=1) as (c, _):
        status, failing = c.post("/api/episodes", {**GOOD, "method": "visual_mpc"})
        assert status == 201, failing
        state = c.wait(failing["id"])
        assert state["status"] == "failed" and "cannot predict" in state["error"]
        _, after = c.post("/api/episodes", GOOD)
        assert c.wait(after["id"])["status"] == "done"


def test_the_event_loop_answers_while_the_planner_works():
    with serving(sleep_s=3.0) as (c, _):
        _, created = c.post("/api/episodes", {**GOOD, "method": "visual_mpc"})
        c.wait(created["id"], until=("running",))
        time.sleep(0.3)  # inside the model call now
        tic = time.monotonic()
        assert c.get("/api/config")[0] == 200
        assert c.get(f"/api/episodes/{created['id']}")[1]["status"] == "running"
        assert time.monotonic() - tic < 1.5
        assert c.wait(created["id"])["status"] == "failed"


def test_a_burst_of_20_requests_gets_no_5xx_and_the_server_still_answers(client):
    requests = []
    for i in range(20):
        kind = i % 5
        if kind == 0:
            requests.append(("POST", "/api/episodes", {**GOOD, "method": "initial"}))
        elif kind == 1:
            requests.append(("POST", "/api/episodes", {**GOOD, "pixels": [[99, 99]]}))
        elif kind == 2:
            requests.append(("GET", "/api/scenes", None))
        elif kind == 3:
            requests.append(("GET", f"/api/scenes/random-train-{i}/image.png", None))
        else:
            requests.append(("GET", "/api/episodes/nope", None))
    with ThreadPoolExecutor(max_workers=20) as pool:
        answers = list(pool.map(lambda r: client.call(*r), requests))
    statuses = [s for s, _ in answers]
    assert all(s < 500 for s in statuses), statuses
    assert set(statuses) <= {200, 201, 400, 404, 429}, statuses
    assert statuses.count(201) + statuses.count(429) == 4 and statuses.count(201) >= 1
    for (status, body), (method, _, _) in zip(answers, requests):
        if status == 201:
            assert client.wait(body["id"])["status"] == "done"
    assert client.get("/api/config")[0] == 200


# -- the command -------------------------------------------------------------------------------------
def serve_args(**overrides):
    import argparse

    from vfmpc.serve import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    argv = []
    for key, value in overrides.items():
        argv += ["--" + key, str(value)]
    return cli.run(parser.parse_args(argv))


@pytest.mark.parametrize("overrides,field", [
    ({"tasks": "nope"}, "tasks:"),
    ({"port": 70000}, "port:"),
    ({"queue": 0}, "queue:"),
    ({"checkpoint": "/no/such.pt"}, "checkpoint:"),
    ({"backend": "turbo"}, "backend must be one of auto, eager"),
    ({"device": "tpu"}, "device:"),
])
def test_serve_user_errors_are_one_line_and_exit_2(overrides, field, capsys):
    assert serve_args(**overrides) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"vfmpc serve: error: {field}") and "\n" not in err


def test_serve_reports_a_port_in_use(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        assert serve_args(port=busy.getsockname()[1]) == 2
    assert capsys.readouterr().err.startswith("vfmpc serve: error: port: cannot listen on 127.0.0.1:")
