"""Random pushes for self-supervised data collection (the paper's random pushing policy).

Every step draws a new random commanded target for the pusher. To make a good share of the
steps move something, the targets are biased: most of the time they lie a few centimetres
*beyond* the centre of a "focus" object (seen from the pusher), so the pusher drives through
it; the focus object persists for a few steps; the rest of the time the target is anywhere in
the bin. Uses ground-truth object positions, which is fine for collecting data (the paper's
robots pushed randomly in cluttered bins, so contacts were frequent by construction).
"""
from __future__ import annotations

import numpy as np

from vfmpc.sim.scene import PUSHER_LIMIT


def yaw_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest signed angle a - b."""
    return (a - b + np.pi) % (2.0 * np.pi) - np.pi


def moved_objects(before: np.ndarray, after: np.ndarray, min_shift: float = 0.002,
                  min_turn: float = 0.03) -> np.ndarray:
    """bool [N]: which objects moved more than ``min_shift`` m or turned more than
    ``min_turn`` rad between two pose arrays [N, 3] of (x, y, yaw)."""
    shift = np.linalg.norm(after[:, :2] - before[:, :2], axis=1)
    turn = np.abs(yaw_difference(after[:, 2], before[:, 2]))
    return (shift > min_shift) | (turn > min_turn)


class RandomPusher:
    """Biased random pushes; ``action(env)`` returns the next action in [-1, 1].

    ``speed`` (LO, HI): each step's commanded move is scaled by a factor drawn uniformly from
    it (before the noise). The default (0.6, 1.0) made the shipped data set, where only ~16 %
    of the steps stay inside the planner's default half-range box; a lower LO spends more of
    the data on the short moves the planner makes.
    """

    def __init__(self, rng: np.random.Generator, toward_object_prob: float = 0.85,
                 keep_focus_prob: float = 0.85, action_noise: float = 0.25,
                 lift_prob: float = 0.1, speed: tuple[float, float] = (0.6, 1.0)) -> None:
        lo, hi = speed
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"speed: expected 0 <= LO <= HI <= 1, got {speed!r}")
        self.rng = rng
        self.speed = (float(lo), float(hi))
        self.toward_object_prob = toward_object_prob
        self.keep_focus_prob = keep_focus_prob
        self.action_noise = action_noise
        self.lift_prob = lift_prob
        self._focus: int | None = None

    def reset(self) -> None:
        self._focus = None

    def _target(self, env) -> np.ndarray:
        rng = self.rng
        poses = env.object_poses()
        if rng.random() >= self.toward_object_prob or len(poses) == 0:
            self._focus = None
            return rng.uniform(-PUSHER_LIMIT, PUSHER_LIMIT, size=2)
        if self._focus is None or self._focus >= len(poses) or rng.random() >= self.keep_focus_prob:
            self._focus = int(rng.integers(len(poses)))
        centre = poses[self._focus, :2]
        pusher = env.pusher_target[:2]
        direction = centre - pusher
        dist = float(np.linalg.norm(direction))
        direction = direction / dist if dist > 1e-6 else rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        overshoot = rng.uniform(0.02, 0.08)
        return centre + overshoot * direction + rng.normal(0.0, 0.015, size=2)

    def action(self, env) -> np.ndarray:
        target = np.clip(self._target(env), -PUSHER_LIMIT, PUSHER_LIMIT)
        delta = (target - env.pusher_target[:2]) / env.max_step
        norm = float(np.linalg.norm(delta))
        if norm > 1.0:  # full speed towards the target, not just along the larger axis
            delta /= norm
        delta = delta * self.rng.uniform(*self.speed) + self.rng.normal(0.0, self.action_noise, size=2)
        action = np.clip(delta, -1.0, 1.0)
        if env.lift:
            lift = 1.0 if self.rng.random() < self.lift_prob else -1.0
            action = np.append(action, np.clip(lift + self.rng.normal(0.0, 0.2), -1.0, 1.0))
        return action.astype(np.float32)


class StraightPusher:
    """One straight push through an object per episode; ``action(env)`` as ``RandomPusher``.

    At the first step it picks the object nearest the pusher and a point on it (its centre
    shifted sideways by up to ``offset`` of its footprint radius, so that some pushes turn the
    object), then drives along the line from the pusher through that point: at full speed while
    it is more than ``approach`` metres from the object's footprint circle, then at one speed
    drawn from ``speed`` for the rest of the episode, with a little noise. These are the moves a planner
    makes (steady, mostly within its half-range box, the pusher behind the object), which the
    random pushes, re-aimed every step, seldom contain.
    """

    def __init__(self, rng: np.random.Generator, speed: tuple[float, float] = (0.15, 0.7),
                 offset: float = 0.6, action_noise: float = 0.05, approach: float = 0.012) -> None:
        lo, hi = speed
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"speed: expected 0 <= LO <= HI <= 1, got {speed!r}")
        if not 0.0 <= offset <= 1.0:
            raise ValueError(f"offset: expected a share of the radius in [0, 1], got {offset!r}")
        self.rng = rng
        self.speed = (float(lo), float(hi))
        self.offset = float(offset)
        self.action_noise = float(action_noise)
        self.approach = float(approach)
        self._direction: np.ndarray | None = None
        self._push_speed = 0.0
        self._target: tuple[np.ndarray, float] | None = None  # aim point, footprint radius

    def reset(self) -> None:
        self._direction = None
        self._target = None

    def _aim(self, env) -> np.ndarray:
        from vfmpc.sim.objects import footprint_radius

        rng = self.rng
        pusher = env.pusher_target[:2]
        poses = env.object_poses()
        if len(poses) == 0:
            direction = rng.normal(size=2)
            self._target = None
        else:
            nearest = int(np.argmin(np.linalg.norm(poses[:, :2] - pusher, axis=1)))
            spec = env.scene.objects[nearest]
            direction = poses[nearest, :2] - pusher
            dist = float(np.linalg.norm(direction))
            direction = direction / dist if dist > 1e-6 else rng.normal(size=2)
            side = np.array([-direction[1], direction[0]])
            lateral = rng.uniform(-self.offset, self.offset) * footprint_radius(spec.shape, spec.size)
            direction = poses[nearest, :2] + lateral * side - pusher
            self._target = (poses[nearest, :2].copy(), footprint_radius(spec.shape, spec.size))
        return direction / max(float(np.linalg.norm(direction)), 1e-9)

    def action(self, env) -> np.ndarray:
        from vfmpc.sim.scene import PUSHER_RADIUS

        if self._direction is None:
            self._direction = self._aim(env)
            self._push_speed = self.rng.uniform(*self.speed)
        speed = self._push_speed
        if self._target is not None:
            centre, radius = self._target
            gap = float(np.linalg.norm(env.pusher_target[:2] - centre)) - radius - PUSHER_RADIUS
            if gap > self.approach:
                speed = max(speed, min(1.0, gap / env.max_step))
        action = np.clip(self._direction * speed + self.rng.normal(0.0, self.action_noise, size=2),
                         -1.0, 1.0)
        if env.lift:
            action = np.append(action, -1.0)
        return action.astype(np.float32)
