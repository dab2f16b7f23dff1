"""``vfmpc serve``'s JSON API against a real uvicorn server in this process: scenes, a clicked
episode end to end, every bad input, unknown ids, the bounded queue, stopping, a failing
episode, a burst of requests, and an event loop that answers while the planner works."""
from __future__ import annotations

import io
import json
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


@contextmanager
def serving(sleep_s: float = 0.0, **app_options):
    """The app on a free port of 127.0.0.1, served by uvicorn on a thread; yields a client."""
    from vfmpc.serve.app import create_app

    app = create_app(SUITE, lambda: SlowFailingModel(sleep_s), **app_options)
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

    def call(self, method: str, path: str, body=None, raw: bytes | None = None):
        """(status, decoded JSON or bytes)."""
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        request = urllib.request.Request(self.base + path, data=data, method=method,
                                         headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                status, content, kind = response.status, response.read(), response.headers.get("Content-Type", "")
        except urllib.error.HTTPError as err:
            status, content, kind = err.code, err.read(), err.headers.get("Content-Type", "")
        return status, (json.loads(content) if kind.startswith("application/json") else content)

    def get(self, path):
        return self.call("GET", path)

    def post(self, path, body=None, raw=None):
        return self.call("POST", path, body, raw)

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
    with serving(queue_size=4) as (c, _):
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
]


@pytest.mark.parametrize("body,field", BAD, ids=[f"{i}-{f}" for i, (_, f) in enumerate(BAD)])
def test_bad_input_is_a_400_naming_the_field(client, body, field):
    status, answer = client.post("/api/episodes", body)
    assert status == 400, answer
    assert answer["error"].startswith(field), answer["error"]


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
