"""The paper's baselines (section V-B) and two references.

- ``RandomPolicy``: uniform actions in ``[-1, 1]^A``.
- ``MoveToGoal``: servo the end effector to the goal pixel through the calibrated camera.
- ``Servo``: move the end effector along the (calibrated) vector from the tracked designated
  pixel to its goal, replanning every step with the tracker (``FlowTracker``).
- ``OracleMPC``: the visual-MPC CEM schedule with the true simulator (state cloned per sample)
  as the model, scored by the true final pixel distance: the upper bound of planning with H=3.
- ``DoNothing``: the "initial pixel position" row of Table I.
- ``StraightPush``: one constant action for the whole episode, aimed past the centre of the
  designated object so that the pusher drives into it and keeps turning it (a long one-way
  push; the tracking benchmark's ``straight``).

As in the paper, the two servoing baselines use the first designated pixel only. Only these
calibrated baselines use the camera model; visual MPC never does.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from vfmpc.control.controller import CEMController, CEMSchedule, Controller
from vfmpc.control.tracking import DesignatedPoint, ground_truth_pixels

__all__ = ["RandomPolicy", "MoveToGoal", "Servo", "OracleMPC", "DoNothing", "StraightPush", "pixel_to_plane",
           "simulated_pixels"]


def simulated_pixels(env: Any, points: Sequence[DesignatedPoint], image_size: int,
                     sequences: np.ndarray) -> np.ndarray:
    """The true pixels of ``points`` after each action sequence of ``sequences`` [M, H, A],
    every one rolled out from the current simulator state, which is restored afterwards:
    [M, P, 2]."""
    saved = env.get_sim_state()
    ends = []
    try:
        for sequence in sequences:
            env.set_sim_state(saved)
            for action in sequence:
                env.advance(action)
            ends.append(ground_truth_pixels(env, points, image_size))
    finally:
        env.set_sim_state(saved)
    return np.stack(ends)


def pixel_to_plane(env: Any, pixels: np.ndarray, height: float, size: int | None = None) -> np.ndarray:
    """Table-frame (x, y) of the points at height ``height`` (metres) whose camera rays pass
    through ``pixels`` (row, col): the calibrated camera model, inverted."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return np.asarray(env.pixel_to_table(pixels, size=size, height=float(height)), dtype=np.float64)


def _displacement_action(env: Any, displacement: np.ndarray, action_dim: int) -> np.ndarray:
    """The action that moves the pusher by ``displacement`` (metres), clipped to one step."""
    action = np.zeros(action_dim, np.float32)
    move = np.asarray(displacement, np.float64) / float(env.max_step)
    norm = float(np.linalg.norm(move))
    if norm > 1.0:
        move /= norm
    action[:2] = move
    return action


def _action_dim(env: Any) -> int:
    return int(env.action_space.shape[0])


class DoNothing(Controller):
    """Zero actions: the designated pixel stays where it starts."""

    name = "initial"

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        return np.zeros(_action_dim(env), np.float32)


class RandomPolicy(Controller):
    """Actions drawn uniformly from ``[-1, 1]^A`` every step."""

    name = "random"

    def __init__(self, seed: int = 0):
        super().__init__()
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        self._rng = np.random.default_rng(self.seed)

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, _action_dim(env)).astype(np.float32)


class StraightPush(Controller):
    """One constant action, drawn from ``seed`` at ``reset``: from the pusher's start towards
    a point ``offset`` metres (either side, its size drawn) beside the centre of the first
    designated point's object, at ``speed`` (action norm, drawn). The pusher drives into the
    object off its centre and keeps turning it for the whole episode; it never looks at the
    pixels or the goals."""

    name = "straight"

    def __init__(self, obj: int = 0, seed: int = 0, offset: tuple[float, float] = (0.004, 0.012),
                 speed: tuple[float, float] = (0.35, 0.6)):
        super().__init__()
        if isinstance(obj, bool) or not isinstance(obj, (int, np.integer)) or obj < 0:
            raise ValueError(f"obj: expected an object index >= 0, got {obj!r}")
        for label, (lo, hi) in (("offset", offset), ("speed", speed)):
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"{label}: expected 0 <= low <= high, got {(lo, hi)!r}")
        if speed[1] > 1.0:
            raise ValueError(f"speed: expected an action norm <= 1, got {speed!r}")
        self.obj = int(obj)
        self.seed = int(seed)
        self.offset = (float(offset[0]), float(offset[1]))
        self.speed = (float(speed[0]), float(speed[1]))
        self.action = np.zeros(2, np.float32)

    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        rng = np.random.default_rng(self.seed)
        centre = np.asarray(self.env.object_pose(self.obj)[:2], np.float64)
        start = np.asarray(self.env.pusher_xy, np.float64)
        towards = centre - start
        distance = float(np.linalg.norm(towards))
        if distance < 1e-9:
            raise ValueError("obj: the pusher starts at the object's centre; no direction to push in")
        normal = np.array([-towards[1], towards[0]]) / distance
        side = 1.0 if rng.random() < 0.5 else -1.0
        aim = centre + side * rng.uniform(*self.offset) * normal
        direction = (aim - start) / np.linalg.norm(aim - start)
        self.action = (rng.uniform(*self.speed) * direction).astype(np.float32)

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        action = np.zeros(_action_dim(env), np.float32)
        action[:2] = self.action
        return action


class MoveToGoal(Controller):
    """Servo the end effector to where the camera sees the (first) goal pixel.

    The target is the point at the pusher's own height that projects onto the goal pixel, so
    the end effector's pixel reaches the goal pixel exactly.
    """

    name = "move_to_goal"

    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        height = float(np.asarray(obs["state"])[2])
        self.target = pixel_to_plane(self.env, self.goals[:1], height)[0]

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        return _displacement_action(env, self.target - np.asarray(env.pusher_xy), _action_dim(env))


class Servo(Controller):
    """Move the end effector along the calibrated vector from the tracked (first) designated
    pixel to its goal, re-tracking (``FlowTracker``) and replanning every step."""

    name = "servo"
    uses_tracker = True

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        tic = time.perf_counter()
        if self.t > 0:
            self.pixels = self.tracker.update(self.tracker.capture(env, obs))
        flow_s = time.perf_counter() - tic
        ends = pixel_to_plane(env, np.vstack([self.pixels[:1], self.goals[:1]]), 0.0)
        action = _displacement_action(env, ends[1] - ends[0], _action_dim(env))
        self.timings.append({"flow_s": flow_s, "total_s": time.perf_counter() - tic})
        return action


class OracleMPC(CEMController):
    """CEM with the true simulator as the model: every sample is rolled out from a clone of
    the current physics state and scored by the true final distance of the designated
    points to their goals (sum over points, negated)."""

    name = "oracle_mpc"

    def __init__(
        self,
        points: Sequence[DesignatedPoint],
        action_dim: int = 2,
        schedule: CEMSchedule | None = None,
        seed: int = 0,
    ):
        super().__init__(action_dim, schedule, seed)
        self.points = list(points)

    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        self.image_size = int(np.asarray(obs["image"]).shape[0])

    def _score(self, actions: np.ndarray, iteration: int) -> tuple[np.ndarray, dict[str, Any]]:
        tic = time.perf_counter()
        final = simulated_pixels(self.env, self.points, self.image_size, actions)
        scores = -np.linalg.norm(final - self.goals[None], axis=2).sum(axis=1)
        self._timing["model_s"] += time.perf_counter() - tic
        return scores, {}
