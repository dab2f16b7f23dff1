"""How well a video model predicts where the designated pixels go: the quantity the planner
scores, measured on closed-loop pushes rather than as image error.

PSNR rewards getting the background and the pusher right; a pushed object is a few dozen of
4,096 pixels. Here each task of a suite is rolled out with a scripted push (the ``servo``
baseline with the simulator's own pixel track, so every model is measured on the same
frames and actions), and at every step the model is given the last two frames and the next
``horizon`` executed actions. The designated pixels' one-hot distributions are pushed through
the predicted flow (``propagate_cdna``), and their expected positions are compared with the
simulator's projection ``horizon`` steps later:

- ``error``: mean end-point error (px) of the expected position; ``stay`` is the same for a
  model that predicts no motion at all (the copy-last baseline of pixel motion);
- ``motion_ratio``: predicted motion along the true motion over the true motion (1 is right,
  0 is "nothing moves"), and ``lateral``: the mean error across it;
- over the windows where the pixel truly moved at least ``min_motion`` px (``moving``) and
  over all windows (``all``).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from vfmpc.eval.tasks import TaskSuite

__all__ = ["MotionWindow", "record_rollouts", "score_motion", "format_motion_table", "motion_sheet"]

DEFAULT_HORIZON = 3
MIN_MOTION_PX = 0.5


class MotionWindow:
    """One scored window: two context frames and states, ``horizon`` actions, the designated
    pixels at the last context frame and ``horizon`` steps later (ground truth)."""

    __slots__ = ("task", "step", "images", "states", "actions", "start", "end")

    def __init__(self, task: str, step: int, images: np.ndarray, states: np.ndarray, actions: np.ndarray,
                 start: np.ndarray, end: np.ndarray) -> None:
        self.task, self.step = task, step
        self.images, self.states, self.actions = images, states, actions
        self.start, self.end = start, end


def record_rollouts(suite: TaskSuite, horizon: int = DEFAULT_HORIZON, steps: int | None = None,
                    env: Any = None, speed: float = 1.0) -> list[MotionWindow]:
    """Scripted pushes on every task (servo, simulator pixel track); the scored windows.
    ``speed`` scales the servo's actions (0.5: the planner's default half-range bound). An env
    that is not given is made here and closed afterwards."""
    from vfmpc.sim import PushEnv

    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
    if not (np.isfinite(speed) and 0.0 < speed <= 1.0):
        raise ValueError(f"speed: expected a share in (0, 1], got {speed!r}")
    size = suite.image_size
    own_env = env is None
    env = PushEnv(image_size=size) if own_env else env
    try:
        return [w for task in suite.tasks for w in _task_windows(env, task, size, horizon, steps, speed)]
    finally:
        if own_env:
            env.close()


def _task_windows(env: Any, task: Any, size: int, horizon: int, steps: int | None,
                  speed: float) -> list[MotionWindow]:
    from vfmpc.control import Servo
    from vfmpc.control.tracking import ground_truth_pixels, make_tracker

    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, size)
    policy = Servo()
    policy.reset(env, obs, start, goals, make_tracker("oracle", size, task.designated))
    images = [np.asarray(obs["image"]).copy()]
    states = [np.asarray(obs["state"], np.float32).copy()]
    truth = [start.copy()]
    actions: list[np.ndarray] = []
    for _ in range(steps or task.steps):
        action = np.asarray(policy.act(env, obs), np.float32) * np.float32(speed)
        obs, _, terminated, truncated, _ = env.step(action)
        actions.append(action)
        images.append(np.asarray(obs["image"]).copy())
        states.append(np.asarray(obs["state"], np.float32).copy())
        truth.append(ground_truth_pixels(env, task.designated, size))
        if terminated or truncated:
            break
    policy.close()
    # Step k has frames k-1, k as context (frame 0 repeated at k = 0, as VisualMPC does).
    windows = []
    for k in range(0, len(actions) - horizon + 1):
        ctx = [images[max(k - 1, 0)], images[k]]
        st = [states[max(k - 1, 0)], states[k]]
        windows.append(MotionWindow(task.name, k, np.stack(ctx), np.stack(st),
                                    np.stack(actions[k:k + horizon]), truth[k], truth[k + horizon]))
    return windows


def _predicted_maps(predictor: Any, window: MotionWindow) -> np.ndarray:
    """The designated pixels' distributions after the window's actions, [P, h, w]."""
    from vfmpc import propagate_cdna

    pred = predictor.predict_flows(window.images, window.states, window.actions[None])
    if getattr(pred, "kernels", None) is None:
        raise ValueError("checkpoint: pixel-motion scores push pixels through CDNA kernels; "
                         "this model predicts no kernels (a DNA model?)")
    size = pred.masks.shape[-1]
    # As VisualMPC does: a point the simulator projects just off the image is scored at its edge.
    start = np.clip(np.asarray(window.start, np.float64), 0.0, size - 1.0)
    return np.asarray(propagate_cdna(np.ascontiguousarray(pred.kernels), np.ascontiguousarray(pred.masks),
                                     start))[0]


def _expected_positions(predictor: Any, window: MotionWindow) -> np.ndarray:
    maps = _predicted_maps(predictor, window)
    h, w = maps.shape[1:]
    rows, cols = np.mgrid[:h, :w]
    mass = maps.sum(axis=(1, 2))
    return np.stack([(maps * rows).sum(axis=(1, 2)) / mass, (maps * cols).sum(axis=(1, 2)) / mass], axis=1)


def score_motion(predictor: Any, windows: Sequence[MotionWindow], min_motion: float = MIN_MOTION_PX) -> dict[str, Any]:
    """Pixel-motion scores of ``predictor`` on ``windows`` (see the module docstring)."""
    if not windows:
        raise ValueError("windows: nothing to score (no task had enough steps for the horizon)")
    rows = []
    for window in windows:
        predicted = _expected_positions(predictor, window)
        for p in range(len(window.start)):
            true_move = window.end[p] - window.start[p]
            pred_move = predicted[p] - window.start[p]
            length = float(np.linalg.norm(true_move))
            along = true_move / length if length > 1e-9 else np.zeros(2)
            across = np.array([-along[1], along[0]])
            err = pred_move - true_move
            rows.append((length, float(pred_move @ along), float(np.linalg.norm(err)), abs(float(err @ across))))
    table = np.asarray(rows)

    def summary(select: np.ndarray) -> dict[str, Any]:
        part = table[select]
        if len(part) == 0:
            return {"points": 0}
        true_total = part[:, 0].sum()
        return {
            "points": int(len(part)),  # (window, designated pixel) pairs
            "true_motion": float(part[:, 0].mean()),
            "error": float(part[:, 2].mean()),
            "stay": float(part[:, 0].mean()),  # predicting no motion errs by the motion itself
            "motion_ratio": float(part[:, 1].sum() / true_total) if true_total > 0 else None,  # JSON null
            "lateral": float(part[:, 3].mean()),
        }

    return {"moving": summary(table[:, 0] >= min_motion), "all": summary(np.ones(len(table), bool)),
            "windows": len(windows), "min_motion_px": float(min_motion),
            "horizon": int(windows[0].actions.shape[0])}


def format_motion_table(results: dict[str, dict[str, Any]]) -> str:
    """One row per checkpoint: the moving windows' scores, then all windows' error."""
    head = f"{'checkpoint':<40} {'points':>7} {'true px':>8} {'error':>6} {'stay':>6} {'ratio':>6} {'lateral':>8} {'all: error':>10} {'stay':>6}"
    lines = [head, "-" * len(head)]
    for name, r in results.items():
        m, a = r["moving"], r["all"]
        if m.get("points", 0) == 0:
            lines.append(f"{name:<40} {0:>7}")
            continue
        lines.append(f"{name[-40:]:<40} {m['points']:>7} {m['true_motion']:>8.2f} {m['error']:>6.2f} {m['stay']:>6.2f} "
                     f"{m['motion_ratio']:>6.2f} {m['lateral']:>8.2f} {a['error']:>10.2f} {a['stay']:>6.2f}")
    first = next(iter(results.values()))
    lines.append(f"{first['windows']} windows of H = {first['horizon']} steps; points: (window, designated "
                 f"pixel) pairs whose true motion is >= {first['min_motion_px']:g} px; "
                 "ratio: predicted motion along the true one / true motion")
    return "\n".join(lines)


def motion_sheet(predictors: dict[str, Any], windows: Sequence[MotionWindow], count: int = 6,
                 panel: int = 160) -> np.ndarray:
    """A picture of the ``count`` windows with the largest true motion: per row, the last
    context frame (designated pixel red, where it truly went green), then for each predictor
    its predicted distribution (zoomed) with the same two markers."""
    from vfmpc.viz import contact_sheet, draw_markers, zoomed_heatmap, _upscale

    if not windows:
        raise ValueError("windows: nothing to draw")
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count: expected a positive int, got {count!r}")
    order = sorted(windows, key=lambda w: -float(np.linalg.norm(w.end - w.start, axis=1).mean()))[:count]
    tiles, labels = [], []
    for w in order:
        frame = w.images[1]
        size = frame.shape[0]
        tiles.append(draw_markers(_upscale(frame, panel), size, truth=w.start, goals=w.end))
        labels.append(f"{w.task} step {w.step}: {np.linalg.norm(w.end - w.start, axis=1).mean():.1f} px")
        for name, predictor in predictors.items():
            tiles.append(zoomed_heatmap(_predicted_maps(predictor, w), frame, size, w.start, w.end, panel))
            labels.append(name[-24:])
    return contact_sheet(tiles, 1 + len(predictors), labels, panel)
