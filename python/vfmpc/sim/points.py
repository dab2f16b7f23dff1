"""Pixels of points fixed to objects, through any Gymnasium wrappers: where a designated point
is in the camera image (``designate``) and where its goal is (``goal_pixel``), as the task
files define them. Pixels are float64 (row, col) with (0, 0) the centre of the top-left pixel,
at the env's ``image_size`` unless ``size`` says otherwise.

``gymnasium.make("vfmpc/Push-v0")`` returns the ``PushEnv`` inside wrappers (order
enforcing, the environment checker) that pass on only the Gymnasium API; ``push_env`` finds
the ``PushEnv`` methods (``render_camera``, ``project``, ``body_point``, ...) behind them.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["push_env", "designate", "goal_pixel"]


def push_env(env: Any) -> Any:
    """The object holding ``PushEnv``'s methods behind ``env``: ``env`` itself where it has them
    (a ``PushEnv``, or a wrapper that forwards them), else ``env.unwrapped`` (Gymnasium's
    wrappers). Anything else (None, a test's stand-in world) is returned as it is."""
    if env is None or hasattr(env, "render_camera"):
        return env
    inner = getattr(env, "unwrapped", None)
    return inner if inner is not None and hasattr(inner, "render_camera") else env


def designate(env: Any, object: int = 0, local: Sequence[float] = (0.0, 0.0), size: int | None = None) -> np.ndarray:
    """float64 [2]: the pixel (row, col) of the point ``local`` (x, y metres in the object's
    frame, on its top surface: the point the camera sees) of object ``object``, in the scene
    ``env`` was last reset to. Stack the points of a task into the ``[P, 2]`` pixels a
    controller takes: ``np.array([designate(env, 0), designate(env, 1)])``."""
    base = push_env(env)
    world = np.asarray(base.body_point(object, local), np.float64)
    return np.asarray(base.project(world[None], size=size), np.float64).reshape(2)


def goal_pixel(
    env: Any,
    object: int = 0,
    local: Sequence[float] = (0.0, 0.0),
    *,
    offset_px: Sequence[float] | None = None,
    world: Sequence[float] | None = None,
    size: int | None = None,
) -> np.ndarray:
    """float64 [2]: the goal pixel (row, col) of a designated point (``object``, ``local`` as
    in ``designate``), given as exactly one of

    - ``offset_px``: (drow, dcol) pixels from the point's pixel now;
    - ``world``: a table point (x, y) metres, taken at the designated point's height (where
      the point itself should go), or (x, y, z).

    These are the ``offset_px`` and ``world`` goals of the task files."""
    if (offset_px is None) == (world is None):
        raise ValueError("goal_pixel: give exactly one of offset_px=(drow, dcol) or world=(x, y[, z])")
    if offset_px is not None:
        offset = np.asarray(offset_px, np.float64)
        if offset.shape != (2,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"offset_px: expected 2 finite numbers (drow, dcol), got {offset_px!r}")
        return designate(env, object, local, size) + offset
    base = push_env(env)
    point = np.asarray(world, np.float64)
    if point.shape not in ((2,), (3,)) or not np.all(np.isfinite(point)):
        raise ValueError(f"world: expected 2 or 3 finite numbers (x, y[, z]) in metres, got {world!r}")
    if point.size == 2:
        point = np.append(point, np.asarray(base.body_point(object, local), np.float64)[2])
    return np.asarray(base.project(point[None], size=size), np.float64).reshape(2)
