"""Designated-pixel tracking in PushEnv, checked against the simulator's projection."""
from __future__ import annotations

import numpy as np
import pytest

from vfmpc.control import FlowTracker, OracleTracker, Servo, ground_truth_pixels, make_tracker, rescale_pixels
from vfmpc.eval.tasks import load_tasks


def test_rescale_pixels_matches_the_camera_at_both_resolutions(env):
    task = load_tasks("default").tasks[0]
    env.reset(seed=task.seed, options={"scene": task.scene()})
    world = np.array([env.body_point(0, [0.01, -0.005]), env.body_point(0, [0.0, 0.0])])
    low, high = env.project(world, size=64), env.project(world, size=256)
    assert np.allclose(rescale_pixels(high, 256, 64), low, atol=1e-9)
    assert np.allclose(rescale_pixels(low, 64, 256), high, atol=1e-9)


@pytest.mark.parametrize("task_index", [0, 2, 5])
def test_dis_tracking_follows_a_pushed_object(env, task_index):
    """Push the object with the servoing baseline (guided by ground truth, so the push is
    the same whatever the tracker does) and follow its designated pixel with DIS flow."""
    task = load_tasks("default").tasks[task_index]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, 64)
    pusher = Servo()
    pusher.reset(env, obs, start, goals, OracleTracker(task.designated, 64))
    tracker = FlowTracker(64, size=256)
    tracker.reset(env, obs, start)
    moved = 0.0
    for _ in range(6):
        obs, *_ = env.step(pusher.act(env, obs))
        estimate = tracker.update(tracker.capture(env, obs))
        truth = ground_truth_pixels(env, task.designated, 64)
        assert np.linalg.norm(estimate - truth) < 1.5
        moved = float(np.linalg.norm(truth - start))
    assert moved > 2.0  # the object really moved: the test is not of a static scene


def test_tracking_two_points_through_a_rotation(env):
    task = load_tasks("rotate").tasks[0]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, 64)
    pusher = Servo()
    pusher.reset(env, obs, start, goals, OracleTracker(task.designated, 64))
    tracker = make_tracker("flow", 64, task.designated)
    tracker.reset(env, obs, start)
    yaw0 = env.object_pose(0)[2]
    for _ in range(6):
        obs, *_ = env.step(pusher.act(env, obs))
        estimate = tracker.update(tracker.capture(env, obs))
        truth = ground_truth_pixels(env, task.designated, 64)
        assert np.linalg.norm(estimate - truth, axis=1).max() < 1.5
    assert abs(env.object_pose(0)[2] - yaw0) > np.radians(3)


def test_tracker_on_the_observation_itself_and_bad_input(env):
    task = load_tasks("default").tasks[1]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, _ = task.resolve(env, 64)
    tracker = FlowTracker(64, size=None)
    tracker.reset(env, obs, start)
    obs, *_ = env.step(np.zeros(2, np.float32))
    assert np.linalg.norm(tracker.update(tracker.capture(env, obs)) - start) < 0.5  # nothing moved
    with pytest.raises(ValueError, match="frame"):
        tracker.update(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="pixels"):
        tracker.reset(env, obs, np.zeros(2))
    with pytest.raises(ValueError, match="preset"):
        FlowTracker(64, preset="slow")
    with pytest.raises(ValueError, match="tracker"):
        make_tracker("magic", 64)
    with pytest.raises(ValueError, match="points"):
        make_tracker("oracle", 64)
