"""The baselines do what the paper (and the issue) define them to do."""
from __future__ import annotations

import numpy as np

from vfmpc.control import DoNothing, MoveToGoal, OracleMPC, RandomPolicy, Servo, ground_truth_pixels, pixel_to_plane
from vfmpc.eval.tasks import load_tasks


def pusher_pixel(env, obs) -> np.ndarray:
    return env.project(np.asarray(obs["state"], np.float64)[None])[0]


def test_pixel_to_plane_inverts_the_projection(env):
    task = load_tasks("default").tasks[0]
    env.reset(seed=task.seed, options={"scene": task.scene()})
    points = np.array([[0.03, -0.02, 0.0], [-0.05, 0.04, 0.02], [0.0, 0.1, 0.045]])
    for p in points:
        back = pixel_to_plane(env, env.project(p[None]), p[2])[0]
        assert np.allclose(back, p[:2], atol=1e-9)


def test_move_to_goal_brings_the_end_effector_onto_the_goal_pixel(env):
    # A goal pixel in free space (no object in the way), so the servo alone decides.
    scene = {"robot": 4, "pusher": [-0.1, -0.1],
             "objects": [{"shape": "box", "size": [0.02, 0.02, 0.02], "pos": [0.12, 0.12]}]}
    obs, _ = env.reset(seed=0, options={"scene": scene})
    goal = env.project(np.array([[0.02, 0.05, 0.0]]))
    controller = MoveToGoal()
    controller.reset(env, obs, np.array([[10.0, 10.0]]), goal)
    for _ in range(12):
        obs, *_ = env.step(controller.act(env, obs))
    assert np.linalg.norm(pusher_pixel(env, obs) - goal[0]) < 0.5


def test_servo_moves_along_the_pixel_to_goal_vector(env):
    task = load_tasks("default").tasks[3]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, 64)
    from vfmpc.control import OracleTracker

    controller = Servo()
    controller.reset(env, obs, start, goals, OracleTracker(task.designated, 64))
    action = controller.act(env, obs)
    ends = env.pixel_to_table(np.vstack([start, goals]))
    direction = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    assert np.allclose(action / np.linalg.norm(action), direction, atol=1e-6)
    assert np.linalg.norm(action) <= 1.0 + 1e-6


def test_random_is_uniform_seeded_and_initial_does_nothing(env):
    task = load_tasks("default").tasks[0]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, 64)
    draws = []
    for _ in range(2):
        policy = RandomPolicy(seed=5)
        policy.reset(env, obs, start, goals)
        draws.append(np.array([policy.act(env, obs) for _ in range(400)]))
    assert np.array_equal(draws[0], draws[1])
    assert draws[0].min() >= -1 and draws[0].max() <= 1
    assert abs(draws[0].mean()) < 0.1 and abs(draws[0].std() - 1 / np.sqrt(3)) < 0.05
    still = DoNothing()
    still.reset(env, obs, start, goals)
    assert not np.any(still.act(env, obs))


def test_oracle_mpc_pushes_the_pixel_to_its_goal(env):
    task = load_tasks("default").tasks[0]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, 64)
    controller = OracleMPC(task.designated, seed=0)
    controller.reset(env, obs, start, goals)
    for _ in range(8):
        state_before = env.get_sim_state()
        action = controller.act(env, obs)
        # Planning rolled the clones back: the world is where it was before planning.
        assert np.array_equal(env.get_sim_state().physics, state_before.physics)
        obs, *_ = env.step(action)
    final = np.linalg.norm(ground_truth_pixels(env, task.designated, 64) - goals)
    assert final < 0.3 * np.linalg.norm(start - goals)
    assert controller.timings[0]["samples"] == 40 and controller.timings[1]["samples"] == 20
