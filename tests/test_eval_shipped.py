"""One short closed-loop episode of visual MPC with the shipped checkpoint (``default``)."""
from __future__ import annotations

import numpy as np
import pytest

from vfmpc.control import CEMSchedule, VisualMPC
from vfmpc.eval.episode import CachedCameraEnv, EvalConfig, run_episode
from vfmpc.eval.tasks import load_tasks

STEPS = 6


@pytest.fixture(scope="module")
def predictor():
    from vfmpc.model import load_predictor

    return load_predictor("default")


@pytest.fixture(scope="module")
def env():
    from vfmpc.sim import PushEnv

    env = CachedCameraEnv(PushEnv(image_size=64))
    yield env
    env.close()


def test_shipped_checkpoint_matches_the_suite(predictor):
    assert predictor.image_size == load_tasks("default").image_size
    assert predictor.action_dim == 2


@pytest.mark.slow
@pytest.mark.parametrize("task_index", [0, 1])
def test_short_episode_with_the_shipped_checkpoint(predictor, env, task_index):
    suite = load_tasks("default")
    task = suite.tasks[task_index]
    controller = VisualMPC(predictor, schedule=CEMSchedule(), seed=0)
    record = run_episode(env, suite, task, controller, EvalConfig(steps=STEPS))
    assert record["steps"] == STEPS and not record["truncated"]
    # The paper's schedule ran: one first plan (J=4, M=40) and STEPS-1 replans (J=1, M=20).
    timings = controller.timings
    assert [(t["iterations"], t["samples"]) for t in timings] == [(4, 40)] + [(1, 20)] * (STEPS - 1)
    assert all(t["model_s"] > 0 and t["scoring_s"] > 0 for t in timings)
    # The plan records carry the chosen plan's predicted frames and pixel distribution.
    plan = controller.plans[-1]
    assert plan.predicted_images.shape == (3, 64, 64, 3)
    # The CDNA operator gathers with per-destination masks, so the propagated map is a
    # probability only loosely (its mass is not conserved; seen here 0.4-2.1).
    assert np.all(np.isfinite(plan.probability)) and np.all(plan.probability >= 0)
    assert plan.probability.sum() > 0
    # The learned model pushes the designated pixel towards its goal, and the optical flow
    # followed it.
    assert record["final"] < 0.7 * record["initial"], record["distance_per_step"]
    assert record["tracking_error_max"] < 1.5
    assert np.isfinite(record["final_flow"])

