"""The controller in a user's own loop: on ``gymnasium.make("vfmpc/Push-v0")`` (wrappers that
pass on only the Gymnasium API), with the default tracker, ``act(obs)``, a ``with`` block, and
``VisualMPC.from_checkpoint`` taking every option by name; ``designate`` and ``goal_pixel``
through the wrappers, against the simulator's own projection."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from vfmpc.control import FlowTracker, Servo, VisualMPC, ground_truth_pixels
from vfmpc.eval.episode import CachedCameraEnv
from vfmpc.eval.tasks import load_tasks
from vfmpc.sim import designate, goal_pixel, push_env


@pytest.fixture(scope="module")
def wrapped():
    env = gym.make("vfmpc/Push-v0")
    yield env
    env.close()


def reset_to(env, index: int = 0):
    task = load_tasks("default").tasks[index]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    return task, obs


def test_gym_make_wraps_the_env_and_push_env_finds_it(wrapped):
    assert not hasattr(wrapped, "render_camera")  # the wrappers pass on only the Gymnasium API
    assert push_env(wrapped) is wrapped.unwrapped
    base = wrapped.unwrapped
    assert push_env(base) is base
    cached = CachedCameraEnv(base)
    assert push_env(cached) is cached  # a wrapper that forwards the methods is kept (its cache)
    assert push_env(None) is None


def test_designate_and_goal_pixel_through_the_wrappers(wrapped):
    task, _ = reset_to(wrapped, 1)
    base = wrapped.unwrapped
    point = task.designated[0]
    truth = ground_truth_pixels(base, [point], 64)[0]
    assert np.array_equal(designate(wrapped, point.object, point.local), truth)
    assert designate(wrapped, point.object, point.local).shape == (2,)
    assert np.array_equal(designate(wrapped, point.object, point.local, size=256),
                          ground_truth_pixels(base, [point], 256)[0])
    offset = goal_pixel(wrapped, point.object, point.local, offset_px=(1.5, -2.0))
    assert np.allclose(offset, truth + [1.5, -2.0])
    # a world goal with two numbers is taken at the point's height: the point's own x, y is its pixel
    x, y, z = base.body_point(point.object, point.local)
    assert np.allclose(goal_pixel(wrapped, point.object, point.local, world=(x, y)), truth, atol=1e-9)
    assert np.allclose(goal_pixel(wrapped, point.object, point.local, world=(x, y, z)), truth, atol=1e-9)
    on_table = goal_pixel(wrapped, point.object, point.local, world=(x, y, 0.0))
    assert np.allclose(on_table, base.project(np.array([[x, y, 0.0]]))[0])
    assert not np.allclose(on_table, truth)  # the table under the point is not the point
    for bad in ({}, {"offset_px": (1, 2), "world": (0, 0)}):
        with pytest.raises(ValueError, match="exactly one"):
            goal_pixel(wrapped, **bad)
    with pytest.raises(ValueError, match="offset_px"):
        goal_pixel(wrapped, offset_px=(1.0,))
    with pytest.raises(ValueError, match="world"):
        goal_pixel(wrapped, world=(0.0, float("nan")))


def test_the_task_files_goals_resolve_through_the_helpers(wrapped):
    task, _ = reset_to(wrapped, 2)
    start, goals = task.resolve(wrapped, 64)  # a wrapped env works for the tasks too
    point, goal = task.designated[0], task.goals[0]
    assert np.array_equal(start[0], designate(wrapped, point.object, point.local))
    assert np.allclose(goals[0], goal_pixel(wrapped, point.object, point.local, **{goal.kind: goal.value}))


def test_a_flow_tracker_on_a_wrapped_env(wrapped):
    # The crash: FlowTracker(64) on a gym.make env read env.render_camera.
    task, obs = reset_to(wrapped, 0)
    start = designate(wrapped, task.designated[0].object, task.designated[0].local)[None]
    tracker = FlowTracker(64)
    tracker.reset(wrapped, obs, start)
    obs, *_ = wrapped.step(np.zeros(2, np.float32))
    assert np.linalg.norm(tracker.update(tracker.capture(wrapped, obs)) - start) < 0.5  # nothing moved


def test_reset_makes_the_default_tracker_and_act_takes_the_observation(wrapped):
    task, obs = reset_to(wrapped, 3)
    start, goals = task.resolve(wrapped, 64)
    with Servo() as servo:
        servo.reset(wrapped, obs, start, goals)
        assert isinstance(servo.tracker, FlowTracker) and servo.tracker.size == 256
        assert servo.env is wrapped.unwrapped
        first = servo.act(obs)
    # the older act(env, obs) gives the same action on the same state
    again = Servo()
    again.reset(wrapped, obs, start, goals)
    assert np.array_equal(again.act(wrapped, obs), first)
    with pytest.raises(ValueError, match="reset"):
        Servo().act(obs)
    with pytest.raises(TypeError, match="obs"):
        again.act(wrapped, obs, None)


def test_a_with_block_closes_the_controller():
    closed = []

    class Probe(Servo):
        def close(self) -> None:
            closed.append(True)

    with pytest.raises(RuntimeError):
        with Probe():
            raise RuntimeError("the loop failed")
    assert closed == [True]


def test_from_checkpoint_takes_every_option_by_name():
    mpc = VisualMPC.from_checkpoint("default", cost="distance", neighbourhood=0.0, horizon=2, first_samples=12,
                                    elites=4, replan_samples=8, action_limit=0.25, seed=3, overlap_tracking=False)
    assert (mpc.cost, mpc.neighbourhood, mpc.record, mpc.seed, mpc.overlap_tracking) == ("distance", 0.0, False, 3, False)
    assert (mpc.schedule.horizon, mpc.schedule.first_samples, mpc.schedule.action_limit) == (2, 12, 0.25)
    assert mpc.predictor.image_size == 64 and mpc.predictor.action_dim == 2
    assert VisualMPC.from_checkpoint(record=True).record
    with pytest.raises(TypeError, match="'horizn'"):
        VisualMPC.from_checkpoint(horizn=2)
    with pytest.raises(ValueError, match="goal_sigma"):
        VisualMPC.from_checkpoint(cost="distance", goal_sigma=1.0)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        VisualMPC.from_checkpoint("nope.pt")


def test_visual_mpc_plans_on_a_wrapped_env_with_its_defaults(wrapped):
    task, obs = reset_to(wrapped, 0)
    start, goals = task.resolve(wrapped, 64)
    with VisualMPC.from_checkpoint(first_samples=8, elites=4, replan_samples=8, first_iterations=1) as mpc:
        mpc.reset(wrapped, obs, start, goals)
        for _ in range(2):
            action = mpc.act(obs)
            assert action.shape == (2,) and np.all(np.abs(action) <= 0.5)
            obs, *_ = wrapped.step(action)
        assert len(mpc.plans) == 2 and mpc.plans[0].predicted_images is None  # record is off
        assert mpc.tracker.pixels.shape == (1, 2)

