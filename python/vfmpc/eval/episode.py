"""One closed-loop episode of the evaluation and the metrics of its record.

``run_episode`` runs the loop (reset, act, step, measure) and keeps what it saw in an
``EpisodeLog``; ``episode_record`` turns that log into the report's per-episode record with
the metric functions below (distances, the along/across split of the final error, the
rotation of two-pixel tasks). ``CachedCameraEnv`` renders each camera frame once per step
for the controller's tracker and the measurement tracker.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vfmpc.control.controller import Controller, PlanRecord
from vfmpc.control.mpc import VisualMPCOptions
from vfmpc.control.tracking import FlowTracker, check_tracker, ground_truth_pixels, make_tracker
from vfmpc.eval.tasks import LIMITS as TASK_LIMITS
from vfmpc.eval.tasks import Task, TaskSuite

__all__ = [
    "EvalConfig",
    "EpisodeTrace",
    "EpisodeLog",
    "CachedCameraEnv",
    "run_episode",
    "episode_record",
    "along_across",
    "rotation_metrics",
    "signed_angle",
]

# A rotation counts as the commanded way above this (degrees): above tracking noise.
RIGHT_WAY_MIN_DEG = 2.0


@dataclass
class EvalConfig:
    """Settings of one evaluation (the defaults of visual MPC's options, the tracking)."""

    cost: str = "logprob"
    goal_sigma: float = 0.0
    tracker: str = "flow"
    track_size: int = 256
    gif_size: int = 192
    steps: int | None = None  # overrides every task's episode length

    def __post_init__(self) -> None:
        # cost and goal_sigma are the defaults of every visual_mpc spec: they must make one.
        VisualMPCOptions(cost=self.cost, goal_sigma=self.goal_sigma)
        check_tracker(self.tracker)
        for name in ("track_size", "gif_size", "steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        if self.steps is not None and self.steps > TASK_LIMITS["steps"]:
            raise ValueError(f"steps: at most {TASK_LIMITS['steps']} (as in a task file), got {self.steps}")


@dataclass
class EpisodeTrace:
    """Everything recorded along one episode (kept only when GIFs are written)."""

    frames: list[np.ndarray] = field(default_factory=list)  # uint8 [gif, gif, 3]
    truth: list[np.ndarray] = field(default_factory=list)  # [P, 2] task pixels
    tracked: list[np.ndarray] = field(default_factory=list)
    plans: list[PlanRecord] = field(default_factory=list)
    goals: np.ndarray | None = None  # [P, 2]

    def add(self, frame: np.ndarray, truth: np.ndarray, tracked: np.ndarray) -> None:
        self.frames.append(frame)
        self.truth.append(truth.copy())
        self.tracked.append(tracked.copy())


@dataclass
class EpisodeLog:
    """What the loop measured: pixels are float64 [P, 2] (row, col) at the task resolution."""

    start: np.ndarray
    goals: np.ndarray
    truth: np.ndarray  # the simulator's pixels after the last step
    tracked: np.ndarray  # the measurement tracker's estimate of them
    yaw_start: np.ndarray  # [objects] radians
    yaw_end: np.ndarray
    tracking_errors: list[float] = field(default_factory=list)  # per step, max over pixels
    actions: list[list[float]] = field(default_factory=list)
    distances: list[float] = field(default_factory=list)  # mean pixel-goal distance, start + per step
    truncated: bool = False
    wall_s: float = 0.0


class CachedCameraEnv:
    """The environment with camera reads cached until the simulation changes: the
    controller's tracker and the evaluation's measurement tracker read the same frame, so it
    is rendered once."""

    def __init__(self, env: Any):
        self._env = env
        self._frames: dict[Any, np.ndarray] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def render_camera(self, size: int | None = None) -> np.ndarray:
        if size not in self._frames:
            self._frames[size] = self._env.render_camera(size)
        return self._frames[size].copy()

    def _changed(self, method: str, *args: Any, **kwargs: Any) -> Any:
        self._frames.clear()
        return getattr(self._env, method)(*args, **kwargs)

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        return self._changed("reset", *args, **kwargs)

    def step(self, action: Any) -> Any:
        return self._changed("step", action)

    def advance(self, action: Any) -> Any:
        return self._changed("advance", action)

    def set_sim_state(self, state: Any) -> None:
        self._changed("set_sim_state", state)


def _yaw(info: dict) -> np.ndarray:
    return np.asarray(info["object_poses"], np.float64)[:, 2].copy()


def _mean_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=1).mean())


def run_episode(
    env: Any,
    suite: TaskSuite,
    task: Task,
    controller: Controller,
    config: EvalConfig,
    tracker: str | None = None,
    trace: EpisodeTrace | None = None,
) -> dict[str, Any]:
    """One closed-loop episode; returns the per-episode record of the report. ``tracker``
    (``flow``, ``flow_v1`` or ``oracle``; default ``config.tracker``) follows the designated pixels for a
    controller that uses a tracker."""
    size = suite.image_size
    obs, info = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, size)
    pixel_tracker = None
    if controller.uses_tracker:
        pixel_tracker = make_tracker(tracker or config.tracker, size, task.designated, size=config.track_size)
    measure = FlowTracker(size, size=config.track_size)
    measure.reset(env, obs, start)
    log = EpisodeLog(start, goals, start, start, _yaw(info), _yaw(info), distances=[_mean_distance(start, goals)])
    controller.reset(env, obs, start, goals, pixel_tracker)
    if trace is not None:
        trace.goals = goals.copy()
        trace.add(env.render_camera(config.gif_size), start, start)
    tic = time.perf_counter()
    try:
        for _ in range(config.steps or task.steps):
            action = controller.act(obs)
            log.actions.append([round(float(a), 6) for a in action])
            obs, _, terminated, log.truncated, info = env.step(action)
            log.truth = ground_truth_pixels(env, task.designated, size)
            log.tracked = measure.update(measure.capture(env, obs))
            log.tracking_errors.append(float(np.linalg.norm(log.tracked - log.truth, axis=1).max()))
            log.distances.append(_mean_distance(log.truth, goals))
            if trace is not None:
                trace.add(env.render_camera(config.gif_size), log.truth, log.tracked)
            if terminated or log.truncated:
                break
    finally:
        controller.close()
    log.wall_s = time.perf_counter() - tic
    log.yaw_end = _yaw(info)
    if trace is not None:
        trace.plans = list(controller.plans)
    return episode_record(task, log, controller.timings)


def episode_record(task: Task, log: EpisodeLog, timings: list[dict[str, float]]) -> dict[str, Any]:
    """The report's record of one episode, from what its loop measured."""
    record: dict[str, Any] = {
        "task": task.name,
        "initial": log.distances[0],
        "final": log.distances[-1],
        "final_flow": _mean_distance(log.tracked, log.goals),
        "tracking_error_final": _mean_distance(log.tracked, log.truth),
        "tracking_error_max": max(log.tracking_errors) if log.tracking_errors else 0.0,
        "tracking_error_per_step": log.tracking_errors,
        "actions": log.actions,
        "distance_per_step": log.distances,
        "steps": len(log.distances) - 1,
        **along_across(log.start, log.goals, log.truth),
        "truncated": bool(log.truncated),
        "wall_s": log.wall_s,
        "timings": timings,
    }
    if len(task.designated) >= 2:
        obj = task.designated[0].object
        record.update(rotation_metrics(log.start, log.goals, log.truth, log.yaw_end[obj] - log.yaw_start[obj]))
    return record


def signed_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) that turns image vector ``a`` onto ``b`` (row, col coordinates)."""
    cross = a[1] * b[0] - a[0] * b[1]
    return float(np.degrees(np.arctan2(cross, float(a @ b))))


def along_across(start: np.ndarray, goals: np.ndarray, final: np.ndarray) -> dict[str, list[float]]:
    """Per designated pixel, the final error split along the start-to-goal direction (+: past
    the goal) and across it (signed, px): overshoot or a sideways slide."""
    along, across = [], []
    for s, g, f in zip(start, goals, final):
        length = float(np.linalg.norm(g - s))
        if length < 1e-9:
            continue
        u = (g - s) / length
        e = f - g
        along.append(float(e @ u))
        across.append(float(e[1] * u[0] - e[0] * u[1]))
    if not along:
        return {}
    return {"final_along": along, "final_across": across}


def rotation_metrics(start: np.ndarray, goals: np.ndarray, final: np.ndarray, yaw_change: float) -> dict[str, Any]:
    """A two-pixel task's rotation: the angle of the first-to-second pixel vector commanded
    (start to goal) and achieved (start to final), the remaining angle error, whether it
    turned the commanded way, and the object's own yaw change (``yaw_change``, radians)."""
    v0, vg, vt = start[1] - start[0], goals[1] - goals[0], final[1] - final[0]
    commanded = signed_angle(v0, vg)
    achieved = signed_angle(v0, vt)
    return {
        "commanded_rotation_deg": commanded,
        "achieved_rotation_deg": achieved,
        "angle_error_initial_deg": abs(commanded),
        "angle_error_final_deg": abs(signed_angle(vt, vg)),
        "right_way": bool(np.sign(achieved) == np.sign(commanded) and abs(achieved) >= RIGHT_WAY_MIN_DEG),
        "object_yaw_change_deg": float(np.degrees(np.angle(np.exp(1j * yaw_change)))),
    }
