"""Visual MPC in a synthetic world whose "video model" is a known flow: every action moves
every pixel by ``GAIN * action`` pixels per step (a bilinear shift kernel on mask channel 1).
CEM + the Rust scoring must find the action that lands the designated pixel on its goal, with
either cost, and the controller must close the loop on a world that moves the same way."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from vfmpc import propagate_cdna
from vfmpc.control import CEMSchedule, FlowTracker, VisualMPC, VisualMPCOptions

SIZE = 32
GAIN = 1.5  # pixels per step at |action| = 1 (kernel radius 2 covers it)
KERNEL = 5


def shift_kernel(shift_rc: np.ndarray) -> np.ndarray:
    """A k x k kernel that moves image content by (drow, dcol) (bilinear for fractions).

    The operator is P'(y, x) = sum_ij K(i, j) P(y + i - r, x + j - r): weight at (i, j) moves
    content by (r - i, r - j)."""
    r = KERNEL // 2
    kernel = np.zeros((KERNEL, KERNEL), np.float32)
    i, j = r - shift_rc[0], r - shift_rc[1]
    i0, j0 = int(np.floor(i)), int(np.floor(j))
    fi, fj = i - i0, j - j0
    for di, wi in ((0, 1 - fi), (1, fi)):
        for dj, wj in ((0, 1 - fj), (1, fj)):
            if wi * wj > 0:
                kernel[i0 + di, j0 + dj] += wi * wj
    return kernel


@dataclass
class Prediction:
    kernels: np.ndarray
    masks: np.ndarray
    images: np.ndarray
    states: np.ndarray


class ShiftPredictor:
    """A stand-in for the video model: action a moves every pixel by GAIN * (a_row, a_col).

    The action's two components are (row, col) image motion, as if the camera looked
    straight down with the action axes on the image axes."""

    image_size = SIZE
    action_dim = 2
    state_dim = 3

    def __init__(self) -> None:
        self.calls: list[int] = []

    def predict_flows(self, context_images, context_states, actions) -> Prediction:
        assert context_images.shape == (2, SIZE, SIZE, 3) and context_images.dtype == np.uint8
        assert context_states.shape == (2, 3)
        m, h, _ = actions.shape
        self.calls.append(m)
        kernels = np.zeros((m, h, 1, KERNEL, KERNEL), np.float32)
        for s in range(m):
            for t in range(h):
                kernels[s, t, 0] = shift_kernel(GAIN * actions[s, t])
        masks = np.zeros((m, h, 2, SIZE, SIZE), np.float32)
        masks[:, :, 1] = 1.0
        images = np.zeros((m, h, SIZE, SIZE, 3), np.float32)
        states = np.zeros((m, h, 3), np.float32)
        return Prediction(kernels, masks, images, states)


@dataclass
class DensePrediction:
    flows: np.ndarray
    images: np.ndarray
    states: np.ndarray


class DenseShiftPredictor(ShiftPredictor):
    """ShiftPredictor's flow as a DNA model predicts it: the same shift kernel at every pixel,
    ``flows [M, H, h, w, k, k]``, and no kernels or masks."""

    def predict_flows(self, context_images, context_states, actions) -> DensePrediction:
        cdna = super().predict_flows(context_images, context_states, actions)
        m, h = actions.shape[:2]
        flows = np.broadcast_to(cdna.kernels[:, :, 0, None, None], (m, h, SIZE, SIZE, KERNEL, KERNEL))
        return DensePrediction(np.ascontiguousarray(flows), cdna.images, cdna.states)


class WorldTracker:
    """Reports the synthetic world's true pixel (the world is the tracker's ground truth)."""

    def __init__(self, world: "ShiftWorld") -> None:
        self.world = world
        self.pixels = np.zeros((1, 2))
        self.last_update_s = 0.0

    def reset(self, env, obs, pixels) -> None:
        self.pixels = np.asarray(pixels, np.float64).copy()

    def capture(self, env, obs):
        return self.world.pixel.copy()

    def update(self, frame):
        self.pixels = np.asarray(frame, np.float64)[None]
        return self.pixels.copy()


class ShiftWorld:
    """The true world: the designated pixel moves by GAIN * action each step."""

    def __init__(self, pixel) -> None:
        self.pixel = np.asarray(pixel, np.float64)

    def observe(self) -> dict:
        image = np.zeros((SIZE, SIZE, 3), np.uint8)
        r, c = np.clip(np.round(self.pixel).astype(int), 0, SIZE - 1)
        image[r, c] = 255
        return {"image": image, "state": np.zeros(3, np.float32)}

    def step(self, action) -> dict:
        self.pixel = self.pixel + GAIN * np.asarray(action, np.float64)
        return self.observe()


def predicted_endpoint(pixel, actions) -> np.ndarray:
    return np.asarray(pixel) + GAIN * np.asarray(actions, np.float64).sum(axis=0)


def test_shift_kernel_moves_a_pixel_through_the_rust_operator():
    kernels = np.stack([shift_kernel(np.array([1.0, -2.0]))] * 2)[None, :, None]
    masks = np.zeros((1, 2, 2, SIZE, SIZE), np.float32)
    masks[:, :, 1] = 1
    maps = propagate_cdna(np.ascontiguousarray(kernels), masks, np.array([[10.0, 12.0]]))
    assert maps.shape == (1, 1, SIZE, SIZE)
    assert maps[0, 0, 12, 8] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("cost,goal_sigma", [("logprob", 0.0), ("logprob", 1.0), ("distance", 0.0)])
@pytest.mark.parametrize("offset", [(3.0, 2.0), (-4.0, 1.0), (1.0, -3.0)])
def test_first_plan_lands_the_pixel_on_the_goal(cost, goal_sigma, offset):
    start = np.array([[16.0, 16.0]])
    goal = start + np.array([offset])
    predictor = ShiftPredictor()
    world = ShiftWorld(start[0])
    # Full-range actions: the farthest goals need 4 px in three tied steps of GAIN px.
    mpc = VisualMPC(predictor, VisualMPCOptions(cost=cost, goal_sigma=goal_sigma), CEMSchedule(action_limit=1.0), seed=3)
    mpc.reset(None, world.observe(), start, goal, WorldTracker(world))
    action = mpc.act(None, world.observe())
    plan = mpc.plans[0]
    # The paper's first plan: J=4 rounds of M=40 samples, one model call per round.
    assert predictor.calls == [40, 40, 40, 40]
    assert np.allclose(plan.actions, plan.actions[0])  # tied actions
    assert np.array_equal(action, plan.actions[0])
    landed = predicted_endpoint(start[0], plan.actions)
    assert np.linalg.norm(landed - goal[0]) < 0.6, (landed, goal)
    # The recorded distribution of the chosen plan sits on the predicted landing point.
    prob = plan.probability[0]
    assert prob.sum() == pytest.approx(1.0, abs=1e-4)
    peak = np.unravel_index(np.argmax(prob), prob.shape)
    assert np.linalg.norm(np.asarray(peak) - landed) < 1.0


@pytest.mark.parametrize("cost", ["logprob", "distance"])
def test_closed_loop_reaches_the_goal_and_replans_with_the_paper_schedule(cost):
    start = np.array([[12.0, 20.0]])
    goal = np.array([[17.5, 15.0]])
    predictor = ShiftPredictor()
    world = ShiftWorld(start[0])
    mpc = VisualMPC(predictor, VisualMPCOptions(cost=cost, goal_sigma=0.5 if cost == "logprob" else 0.0),
                    CEMSchedule(action_limit=1.0), seed=11)
    obs = world.observe()
    mpc.reset(None, obs, start, goal, WorldTracker(world))
    for _ in range(8):
        obs = world.step(mpc.act(None, obs))
    assert np.linalg.norm(world.pixel - goal[0]) < 0.6
    # Replanning: J=1 round of M=20, warm-started.
    assert predictor.calls[:4] == [40] * 4 and predictor.calls[4:] == [20] * 7
    first, replan = mpc.timings[0], mpc.timings[1]
    assert first["first"] == 1.0 and replan["first"] == 0.0
    for key in ("model_s", "scoring_s", "cem_s", "flow_s", "total_s"):
        assert replan[key] >= 0.0
    assert replan["total_s"] >= replan["model_s"] + replan["scoring_s"]


@pytest.mark.parametrize("cost", ["logprob", "distance"])
def test_a_dna_model_plans_as_the_same_flow_given_as_cdna(cost):
    """A DNA prediction (per-pixel kernels, scored by score_dense) of the flow ShiftPredictor
    gives as CDNA kernels and masks must lead to the same plans, step by step."""
    start, goal = np.array([[12.0, 20.0]]), np.array([[16.0, 17.0]])
    runs = []
    for predictor in (ShiftPredictor(), DenseShiftPredictor()):
        world = ShiftWorld(start[0])
        mpc = VisualMPC(predictor, VisualMPCOptions(cost=cost), CEMSchedule(action_limit=1.0), seed=5)
        obs = world.observe()
        mpc.reset(None, obs, start, goal, WorldTracker(world))
        for _ in range(3):
            obs = world.step(mpc.act(None, obs))
        runs.append(mpc.plans)
    for cdna_plan, dna_plan in zip(*runs):
        np.testing.assert_allclose(dna_plan.actions, cdna_plan.actions, atol=1e-6)
        assert dna_plan.score == pytest.approx(cdna_plan.score, rel=1e-5, abs=1e-6)
        np.testing.assert_allclose(dna_plan.probability, cdna_plan.probability, atol=1e-5)
    assert np.linalg.norm(world.pixel - goal[0]) < 1.0


def test_settings_are_overridable_and_validated():
    predictor = ShiftPredictor()
    mpc = VisualMPC(predictor, schedule=CEMSchedule(horizon=2, first_samples=30, first_iterations=2, replan_samples=12,
                                                elites=6))
    assert mpc.schedule == CEMSchedule(horizon=2, first_samples=30, first_iterations=2, replan_samples=12, elites=6)
    world = ShiftWorld([16.0, 16.0])
    mpc.reset(None, world.observe(), np.array([[16.0, 16.0]]), np.array([[18.0, 16.0]]), WorldTracker(world))
    obs = world.step(mpc.act(None, world.observe()))
    mpc.act(None, obs)
    assert predictor.calls == [30, 30, 12]
    assert mpc.plans[0].actions.shape == (2, 2)
    with pytest.raises(ValueError, match="cost"):
        VisualMPCOptions(cost="hinge")
    with pytest.raises(ValueError, match="goal_sigma"):
        VisualMPCOptions(goal_sigma=-1.0)
    with pytest.raises(ValueError, match="goal_sigma"):
        VisualMPCOptions(cost="distance", goal_sigma=1.0)
    with pytest.raises(TypeError, match="horizn"):
        VisualMPC(predictor, horizn=3)
    with pytest.raises(TypeError, match="options"):
        VisualMPC(predictor, {"cost": "distance"})
    with pytest.raises(ValueError, match="elites"):
        VisualMPC(predictor, schedule=CEMSchedule(elites=30))
    # reset without a tracker makes the default one, for pixels at the observation's resolution
    tracker = VisualMPC(predictor).default_tracker(world.observe())
    assert isinstance(tracker, FlowTracker) and tracker.image_size == SIZE and tracker.size == 256
    with pytest.raises(ValueError, match="pixels/goals"):
        VisualMPC(predictor).reset(None, world.observe(), np.zeros((1, 2)), np.zeros((2, 2)), WorldTracker(world))


def test_without_record_the_plans_keep_no_pictures():
    start, goal = np.array([[16.0, 16.0]]), np.array([[18.0, 17.0]])
    predictor = ShiftPredictor()
    world = ShiftWorld(start[0])
    mpc = VisualMPC(predictor, record=False, seed=3)
    mpc.reset(None, world.observe(), start, goal, WorldTracker(world))
    action = mpc.act(None, world.observe())
    (plan,) = mpc.plans
    assert plan.predicted_images is None and plan.probability is None
    assert np.array_equal(action, plan.actions[0]) and np.isfinite(plan.score)


def test_still_candidate_holds_a_pixel_that_is_on_its_goal():
    """With the pixel already on its goal, scoring "hold still" beside the samples makes the
    controller stop; the CEM fit only sees its own samples."""
    start = np.array([[16.0, 16.0]])
    predictor = ShiftPredictor()
    world = ShiftWorld(start[0])
    mpc = VisualMPC(predictor, schedule=CEMSchedule(still_candidate=True), seed=2)
    mpc.reset(None, world.observe(), start, start.copy(), WorldTracker(world))
    action = mpc.act(None, world.observe())
    assert not np.any(action)
    assert predictor.calls == [41, 40, 40, 40]


@pytest.mark.parametrize("cost", ["logprob", "distance"])
def test_action_limit_bounds_every_sample_and_the_loop_still_arrives(cost):
    """The default half-range bound: no sampled or executed action leaves [-0.5, 0.5], and the
    closed loop reaches a goal 5 px away in more (smaller) steps."""
    start = np.array([[12.0, 20.0]])
    goal = np.array([[15.0, 16.0]])
    predictor = ShiftPredictor()
    seen: list[np.ndarray] = []
    original = predictor.predict_flows

    def recording(images, states, actions):
        seen.append(np.asarray(actions).copy())
        return original(images, states, actions)

    predictor.predict_flows = recording
    world = ShiftWorld(start[0])
    mpc = VisualMPC(predictor, VisualMPCOptions(cost=cost, goal_sigma=0.5 if cost == "logprob" else 0.0), seed=5)
    assert mpc.schedule.action_limit == 0.5
    obs = world.observe()
    mpc.reset(None, obs, start, goal, WorldTracker(world))
    executed = []
    for _ in range(12):
        executed.append(mpc.act(None, obs))
        obs = world.step(executed[-1])
    assert np.linalg.norm(world.pixel - goal[0]) < 0.6
    assert max(np.abs(a).max() for a in seen) <= 0.5 + 1e-6
    assert np.abs(np.stack(executed)).max() <= 0.5 + 1e-6
    # At most GAIN * 0.5 px per axis and step, so the 4 px column offset took >= 6 steps.
    columns = start[0, 1] + GAIN * np.cumsum(executed, axis=0)[:, 1]
    reached = int(np.argmax(np.abs(columns - goal[0, 1]) < 0.6))
    assert reached >= 5


def test_action_limit_and_step_weights_are_validated():
    predictor = ShiftPredictor()
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="action_limit"):
            VisualMPC(predictor, schedule=CEMSchedule(action_limit=bad))
    with pytest.raises(ValueError, match="step_weights"):
        VisualMPC(predictor, VisualMPCOptions(step_weights=[1.0, 1.0]))
    assert VisualMPC(predictor, schedule=CEMSchedule(action_limit=1.0)).planner.high == [1.0, 1.0]


def test_neighbourhood_scores_the_mean_over_five_points_per_pixel():
    """neighbourhood=r scores each designated pixel and the 4 points r px away against goals
    shifted alike, averaged: the same as score_cdna on those points with weights 1/5."""
    from vfmpc import score_cdna

    start = np.array([[16.0, 16.0], [10.0, 20.0]])
    goal = start + np.array([[2.0, -1.0], [1.0, 2.0]])
    predictor = ShiftPredictor()
    world = ShiftWorld(start[0])
    mpc = VisualMPC(predictor, VisualMPCOptions(neighbourhood=2.0), seed=1)
    assert VisualMPC(predictor).neighbourhood == 2.0  # the default
    obs = world.observe()
    mpc.reset(None, obs, start, goal, WorldTracker(world))
    mpc._begin_step(None, obs)
    mpc._timing = {k: 0.0 for k in ("model_s", "scoring_s", "flow_s", "flow_wait_s")}
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, (12, 3, 2)).astype(np.float32)
    got, _ = mpc._score(actions, 0)
    pred = predictor.predict_flows(np.stack([obs["image"]] * 2), np.zeros((2, 3), np.float32), actions)
    offsets = [(0, 0), (2, 0), (-2, 0), (0, 2), (0, -2)]
    points = np.array([p + o for p in start for o in offsets], np.float64)
    goals = np.array([g + o for g in goal for o in offsets], np.float64)
    want = score_cdna(pred.kernels, pred.masks, points, goals, pixel_weights=np.full(10, 0.2))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="neighbourhood"):
            VisualMPCOptions(neighbourhood=bad)
