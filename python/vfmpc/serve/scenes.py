"""The scenes the page offers, and what a person's clicks on one mean.

A scene is a task of the server's suite (by name), a random scene (``random-<family>-<seed>``:
1-3 objects of the family, a camera and a pusher start drawn from the seed), or a task dict in
the task-file schema. A click is a pixel (row, col) at the task resolution of the scene's
first frame, the frame the episode starts from. A clicked designated pixel becomes a point
fixed to the object seen there (the task files' ``designated``): the camera ray through the
pixel meets the object's top face, so the simulator can say where that point truly goes; a
clicked goal becomes a ``pixel`` goal.

``SceneCatalog`` owns a ``PushEnv``: the camera's GL context belongs to the thread that first
renders, so every call of one catalog must come from one thread (the server gives it its own).
"""
from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from vfmpc.control.tracking import DesignatedPoint
from vfmpc.eval.tasks import Goal, Task, TaskSuite, parse_tasks
from vfmpc.serve.errors import BadInput, shown

__all__ = ["BadInput", "SceneCatalog", "random_scene_name", "check_pixels", "DEFAULT_STEPS", "MAX_POINTS", "MAX_STEPS"]

DEFAULT_STEPS = 15  # episode length of a random scene (the built-in suites' too)
MAX_POINTS = 2  # designated pixels per episode: one push, or a rotation by two ends
MAX_STEPS = 100  # steps per episode, whichever way they are given (a request, a task dict, a suite task)
_RANDOM = re.compile(r"random-([a-z]+)-(\d{1,9})")
_CACHED_RANDOM = 32  # random scenes kept rendered


def random_scene_name(family: str, seed: int) -> str:
    return f"random-{family}-{seed}"


def check_pixels(value: Any, field: str, image_size: int, count: int | None = None) -> np.ndarray:
    """``[[r, c], ...]`` inside the image as float64 ``[P, 2]`` (1 to ``MAX_POINTS`` of them,
    or exactly ``count``)."""
    if not isinstance(value, list) or not value:
        raise BadInput(f"{field}: expected a list of [row, col] pixels, got {shown(value)}")
    if count is not None and len(value) != count:
        raise BadInput(f"{field}: expected {count} (one per designated pixel), got {len(value)}")
    if len(value) > MAX_POINTS:
        raise BadInput(f"{field}: expected 1 to {MAX_POINTS} pixels, got {len(value)}")
    out = np.empty((len(value), 2))
    for i, pixel in enumerate(value):
        ok = isinstance(pixel, list) and len(pixel) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in pixel
        )
        if not ok:
            raise BadInput(f"{field}[{i}]: expected [row, col] (two finite numbers), got {shown(pixel)}")
        if not all(0 <= v <= image_size - 1 for v in pixel):
            raise BadInput(f"{field}[{i}]: {shown(pixel)} lies outside the {image_size}x{image_size} image")
        out[i] = pixel
    return out


def _plain(pixel: Sequence[float]) -> list[float | int]:
    """A pixel as the request wrote it (28, not 28.0) for messages."""
    return [int(v) if float(v).is_integer() else float(v) for v in pixel]


@dataclass(frozen=True)
class _Rendered:
    image: np.ndarray  # uint8 [size, size, 3], the first frame
    segmentation: np.ndarray  # int32 [size, size], object index per pixel, -1 elsewhere


class SceneCatalog:
    """The suite's tasks and random scenes: first frames, listings, and clicks → tasks."""

    def __init__(self, suite: TaskSuite):
        self.suite = suite
        self.image_size = suite.image_size
        self._tasks = {t.name: t for t in suite.tasks}
        self._env: Any = None
        self._rendered: OrderedDict[str, _Rendered] = OrderedDict()
        self._listing: list[dict[str, Any]] | None = None

    # -- the environment -------------------------------------------------------------------
    def _reset(self, task: Task) -> Any:
        if self._env is None:
            from vfmpc.sim import PushEnv

            self._env = PushEnv(image_size=self.image_size)
        self._env.reset(seed=task.seed, options={"scene": task.scene()})
        return self._env

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    # -- scenes by name ----------------------------------------------------------------------
    def scene_task(self, name: str, field: str = "scene") -> Task:
        """The task of a suite scene, or a random scene's task (no designated points yet)."""
        if name in self._tasks:
            return self._tasks[name]
        match = _RANDOM.fullmatch(name)
        if match is None:
            raise BadInput(
                f"{field}: no scene named {shown(name)} (a task of suite '{self.suite.name}' or "
                f"random-<family>-<seed>)"
            )
        family, seed = match.group(1), int(match.group(2))
        from vfmpc.sim import FAMILIES, NUM_ROBOTS, sample_scene

        if family not in FAMILIES:
            raise BadInput(f"{field}: unknown object family {shown(family)} (choose from {', '.join(FAMILIES)})")
        rng = np.random.default_rng(seed)
        count = int(rng.integers(1, 4))
        robot = int(rng.integers(NUM_ROBOTS))
        scene = sample_scene(rng, family, count, robot).to_dict()
        return Task(name, seed, robot, DEFAULT_STEPS, tuple(scene["pusher"]), tuple(scene["objects"]), (), ())

    def _render(self, name: str | None, task: Task) -> _Rendered:
        """The first frame and its segmentation; those of named scenes are cached."""
        if name is not None and name in self._rendered:
            self._rendered.move_to_end(name)
            return self._rendered[name]
        env = self._reset(task)
        rendered = _Rendered(env.render_camera(self.image_size), env.render_segmentation(self.image_size))
        if name is not None:
            self._rendered[name] = rendered
            while len(self._rendered) > len(self._tasks) + _CACHED_RANDOM:
                # Only random scenes leave the cache (the suite's are few).
                del self._rendered[next(k for k in self._rendered if k not in self._tasks)]
        return rendered

    def image(self, name: str) -> np.ndarray:
        """The first frame of scene ``name`` at the task resolution (uint8 [size, size, 3])."""
        return self._render(name, self.scene_task(name)).image

    def listing(self) -> list[dict[str, Any]]:
        """``[{"name", "pixels", "goals", "steps"}]`` of the suite's tasks, pixels and goals
        (row, col) at the first frame."""
        if self._listing is None:
            out = []
            for task in self.suite.tasks:
                start, goals = task.resolve(self._reset(task), self.image_size)
                out.append({
                    "name": task.name,
                    "pixels": np.round(start, 3).tolist(),
                    "goals": np.round(goals, 3).tolist(),
                    "steps": task.steps,
                })
            self._listing = out
        return self._listing

    # -- an episode's task -------------------------------------------------------------------
    def episode_task(self, scene: Any, pixels: np.ndarray | None, goals: np.ndarray | None, steps: int | None) -> Task:
        """The task an episode runs: scene ``scene`` (a name or a task dict) with the clicked
        ``pixels`` and ``goals`` (float [P, 2], both or neither; neither keeps the task's
        own), ``steps`` long (None: the task's, which must not exceed ``MAX_STEPS`` either)."""
        if isinstance(scene, str):
            task, name = self.scene_task(scene), scene
        elif isinstance(scene, Mapping):
            task, name = self._task_from_dict(scene, with_points=pixels is None), None
        else:
            raise BadInput(f"scene: expected a scene name or a task dict, got {shown(scene)}")
        if steps is None and task.steps > MAX_STEPS:
            where = "scene.steps" if name is None else "steps"
            raise BadInput(
                f"{where}: at most {MAX_STEPS} steps on this server, but scene {shown(task.name)} runs "
                f"{task.steps}; give a smaller steps"
            )
        if pixels is None:
            if not task.designated:
                raise BadInput("pixels: missing; a random scene needs clicked pixels and goals")
            designated, task_goals = task.designated, task.goals
        else:
            rendered = self._render(name, task)
            self._reset(task)  # the object poses the clicks refer to
            designated = tuple(self._designate(rendered, p, f"pixels[{i}]") for i, p in enumerate(pixels))
            task_goals = tuple(Goal("pixel", (float(g[0]), float(g[1]))) for g in goals)
        return Task(task.name, task.seed, task.robot, steps or task.steps, task.pusher, task.objects,
                    designated, task_goals)

    def _task_from_dict(self, data: Mapping[str, Any], with_points: bool) -> Task:
        body = {"name": "custom", "seed": 0, "steps": DEFAULT_STEPS, **data}
        if not with_points:
            # The clicks replace the dict's own points; stand-ins let the schema check the rest.
            body.update(designated=[{"object": 0, "local": [0.0, 0.0]}], goals=[{"offset_px": [0.0, 0.0]}])
        try:
            suite = parse_tasks({"image_size": self.image_size, "tasks": [body]}, "scene")
        except ValueError as exc:
            raise BadInput(str(exc).replace("scene: tasks[0].", "scene.", 1)) from None
        return suite.tasks[0]

    def _designate(self, rendered: _Rendered, pixel: Sequence[float], field: str) -> DesignatedPoint:
        """The point on the top face of the object seen at ``pixel``."""
        from vfmpc.sim import objects as lib

        row, col = (int(round(v)) for v in pixel)
        index = int(rendered.segmentation[row, col])
        if index < 0:
            raise BadInput(f"{field}: {shown(_plain(pixel))} is not on an object (a designated pixel must lie on one)")
        env = self._env
        top = np.asarray(env.body_point(index, (0.0, 0.0)))
        hit = np.asarray(env.pixel_to_table(np.asarray([pixel], np.float64), size=self.image_size, height=top[2]))[0]
        x, y, yaw = env.object_pose(index)
        c, s = np.cos(yaw), np.sin(yaw)
        d = hit - (x, y)
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        # A pixel on a side face meets the top plane beyond the object: keep the point on it.
        spec = env.scene.objects[index]
        half = np.asarray(lib.footprint_half_extents(spec.shape, spec.size))
        local = np.clip(local, -half, half)
        return DesignatedPoint(index, (round(float(local[0]), 5), round(float(local[1]), 5)))
