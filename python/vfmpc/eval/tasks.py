"""Evaluation task files: schema, validation and goal resolution.

A task file is JSON::

    {"image_size": 64,                       # task (= model) resolution, optional, default 64
     "description": "...",                   # optional
     "tasks": [{"name": "t0",                # unique
                "seed": 7,                   # env reset seed
                "robot": 3,                  # camera pose id
                "steps": 15,                 # episode length T
                "pusher": [0.05, -0.12],     # pusher start, table frame (metres)
                "objects": [{"shape": "box", "size": [0.03, 0.02, 0.02], "pos": [0.0, 0.0],
                             "yaw": 0.4, "rgba": [0.8, 0.2, 0.2, 1], "mass": 0.1,
                             "friction": 0.6}],   # the simulator's object schema
                "designated": [{"object": 0, "local": [0.0, 0.0]}],
                "goals": [{"offset_px": [0.0, 5.0]}]}]}

``designated`` are points fixed to an object: ``local`` (x, y) metres in the object's frame
(on its top surface, the point the camera sees). Each goal is exactly one of

- ``offset_px``: (drow, dcol) pixels from the designated point's initial pixel,
- ``pixel``: absolute (row, col) pixel at ``image_size``,
- ``world``: a table point (x, y) metres (or (x, y, z)); with two numbers the point is taken
  at the designated point's initial height, so the goal is where that point should go.

Errors raise ``InputError`` (a ``ValueError``) naming the file and the field, e.g.
``suite.json: tasks[2].designated[0].object: index 3 out of range (the task has 2 objects)``.

Limits (``LIMITS``; each a one-line ``InputError`` naming the file and the field): at most
1,000 tasks per file, 1,000 steps per task of a file (``load_tasks``; ``parse_tasks`` leaves
the steps of a task dict to its caller, which may override them), 16 designated points per
task, a file of at most
16 MB, JSON nested at most 32 levels deep (a valid file needs 6); ``image_size`` in [16,
1024] (``vfmpc.sim.env.MAX_IMAGE_SIZE``, the simulator's framebuffer).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from vfmpc.control.tracking import DesignatedPoint, ground_truth_pixels
from vfmpc.errors import InputError
from vfmpc.fields import check_fields

__all__ = ["Goal", "Task", "TaskSuite", "load_tasks", "parse_tasks", "BUILTIN_SUITES", "GOAL_TYPES", "LIMITS", "first_tasks"]

TASKS_DIR = Path(__file__).with_name("tasks")
BUILTIN_SUITES = ("default", "rotate", "tune", "mixed", "mixed_tune", "track", "track_tune", "track_occlude_tune",
                  "track_arrive_tune", "track_early_tune", "track_turn_tune", "track_turn",
                  "track_hide_tune", "track_hide", "track_fastturn_tune", "track_fastturn",
                  "track_rest_tune", "track_rest")
GOAL_TYPES = ("offset_px", "pixel", "world")
_SUITE_FIELDS = ("image_size", "description", "tasks")
_TASK_FIELDS = ("name", "seed", "robot", "steps", "pusher", "objects", "designated", "goals")
_REQUIRED_TASK_FIELDS = _TASK_FIELDS
# What one task file may ask for: enough for any suite (the built-in ones have 10 tasks of
# 15 steps), small enough that a typo cannot start a run of days or exhaust memory.
LIMITS = {"tasks": 1000, "steps": 1000, "designated": 16, "file_bytes": 16 << 20, "nesting": 32}


@dataclass(frozen=True)
class Goal:
    kind: str  # one of GOAL_TYPES
    value: tuple[float, ...]

    def to_dict(self) -> dict[str, list[float]]:
        return {self.kind: [float(v) for v in self.value]}


@dataclass(frozen=True)
class Task:
    name: str
    seed: int
    robot: int
    steps: int
    pusher: tuple[float, float]
    objects: tuple[dict, ...]  # validated object dicts (the simulator's schema)
    designated: tuple[DesignatedPoint, ...]
    goals: tuple[Goal, ...]

    def scene(self) -> dict[str, Any]:
        """The ``PushEnv.reset(options={"scene": ...})`` dict of this task."""
        return {"robot": self.robot, "pusher": list(self.pusher), "objects": [dict(o) for o in self.objects]}

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "robot": self.robot,
            "steps": self.steps,
            "pusher": list(self.pusher),
            "objects": [dict(o) for o in self.objects],
            "designated": [{"object": p.object, "local": list(p.local)} for p in self.designated],
            "goals": [g.to_dict() for g in self.goals],
        }

    def resolve(self, env: Any, image_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Initial designated pixels and goal pixels, float64 ``[P, 2]``, for the scene that
        ``env`` has just been reset to."""
        from vfmpc.sim.points import goal_pixel

        start = ground_truth_pixels(env, self.designated, image_size)
        goals = np.empty_like(start)
        for i, (goal, point) in enumerate(zip(self.goals, self.designated)):
            if goal.kind == "offset_px":
                goals[i] = start[i] + np.asarray(goal.value)
            elif goal.kind == "pixel":
                goals[i] = goal.value
            else:
                goals[i] = goal_pixel(env, point.object, point.local, world=goal.value, size=image_size)
        return start, goals


@dataclass(frozen=True)
class TaskSuite:
    name: str
    image_size: int
    tasks: tuple[Task, ...]
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"image_size": self.image_size}
        if self.description:
            out["description"] = self.description
        out["tasks"] = [t.to_dict() for t in self.tasks]
        return out


# -- validation helpers ------------------------------------------------------------------------
def _int(value: Any, field: str, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{field}: expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{field}: expected an integer >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{field}: expected an integer <= {maximum}, got {value}")
    return int(value)


def _nesting(data: Any) -> int:
    """Levels of nested lists and dicts in decoded JSON, counted up to one past the limit
    (breadth first: no recursion, and deep input stops early)."""
    depth, level = 0, [data]
    while depth <= LIMITS["nesting"]:
        containers = [v for v in level if isinstance(v, (list, dict))]
        if not containers:
            break
        depth += 1
        level = [x for c in containers for x in (c.values() if isinstance(c, dict) else c)]
    return depth


def _numbers(value: Any, field: str, lengths: tuple[int, ...]) -> tuple[float, ...]:
    want = " or ".join(str(n) for n in lengths)
    if not isinstance(value, (list, tuple)) or len(value) not in lengths:
        raise ValueError(f"{field}: expected a list of {want} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{field}: expected {want} finite numbers, got {value!r}")
        out.append(float(v))
    return tuple(out)


def _parse_task(data: Any, where: str, image_size: int) -> Task:
    from vfmpc.sim.scene import ObjectSpec, Scene

    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    check_fields(data, _TASK_FIELDS, _REQUIRED_TASK_FIELDS, where=where)
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}.name: expected a non-empty string, got {name!r}")
    seed = _int(data["seed"], f"{where}.seed", 0)
    robot = _int(data["robot"], f"{where}.robot", 0)
    steps = _int(data["steps"], f"{where}.steps", 1)
    pusher = _numbers(data["pusher"], f"{where}.pusher", (2,))

    raw_objects = data["objects"]
    if not isinstance(raw_objects, list) or not raw_objects:
        raise ValueError(f"{where}.objects: expected a non-empty list of objects")
    specs = [ObjectSpec.from_dict(o, f"{where}.objects[{j}]") for j, o in enumerate(raw_objects)]
    try:
        Scene(objects=specs, pusher=np.asarray(pusher), robot=robot)
    except ValueError as exc:
        raise ValueError(f"{where}.{exc}") from None
    objects = tuple(s.to_dict() for s in specs)

    raw_points = data["designated"]
    if not isinstance(raw_points, list) or not raw_points:
        raise ValueError(f"{where}.designated: expected a non-empty list of points")
    if len(raw_points) > LIMITS["designated"]:
        raise ValueError(f"{where}.designated: at most {LIMITS['designated']} points per task, got {len(raw_points)}")
    points = []
    for j, p in enumerate(raw_points):
        at = f"{where}.designated[{j}]"
        if not isinstance(p, Mapping):
            raise ValueError(f"{at}: expected an object with 'object' and 'local'")
        check_fields(p, ("object", "local"), ("object", "local"), where=at)
        index = _int(p["object"], f"{at}.object", 0)
        if index >= len(objects):
            raise ValueError(
                f"{at}.object: index {index} out of range (the task has {len(objects)} "
                f"object{'s' if len(objects) != 1 else ''})"
            )
        local = _numbers(p["local"], f"{at}.local", (2,))
        points.append(DesignatedPoint(index, (local[0], local[1])))

    raw_goals = data["goals"]
    if not isinstance(raw_goals, list) or len(raw_goals) != len(points):
        raise ValueError(
            f"{where}.goals: expected a list of {len(points)} goals (one per designated point), "
            f"got {raw_goals!r}"
        )
    goals = []
    for j, g in enumerate(raw_goals):
        at = f"{where}.goals[{j}]"
        if not isinstance(g, Mapping) or len(g) != 1:
            raise ValueError(f"{at}: expected exactly one of {', '.join(GOAL_TYPES)}, got {g!r}")
        kind, value = next(iter(g.items()))
        if kind not in GOAL_TYPES:
            raise ValueError(f"{at}.{kind}: unknown goal type (choose from {', '.join(GOAL_TYPES)})")
        numbers = _numbers(value, f"{at}.{kind}", (2, 3) if kind == "world" else (2,))
        if kind == "pixel" and not all(0 <= v <= image_size - 1 for v in numbers):
            raise ValueError(f"{at}.pixel: {list(numbers)} lies outside the {image_size}x{image_size} image")
        goals.append(Goal(kind, numbers))
    return Task(name, seed, robot, steps, pusher, objects, tuple(points), tuple(goals))


def parse_tasks(data: Any, source: str = "tasks") -> TaskSuite:
    """Validate a decoded task file; errors are ``ValueError("{source}: {field}: ...")``."""
    try:
        if not isinstance(data, Mapping):
            raise ValueError(f"expected a JSON object with a 'tasks' list, got {type(data).__name__}")
        if _nesting(data) > LIMITS["nesting"]:
            raise ValueError(f"nested more than {LIMITS['nesting']} levels deep (a task file needs 6)")
        check_fields(data, _SUITE_FIELDS, ("tasks",))
        from vfmpc.sim.env import MAX_IMAGE_SIZE

        image_size = _int(data.get("image_size", 64), "image_size", 16, MAX_IMAGE_SIZE)
        description = data.get("description", "")
        if not isinstance(description, str):
            raise ValueError(f"description: expected a string, got {description!r}")
        raw = data["tasks"]
        if not isinstance(raw, list) or not raw:
            raise ValueError("tasks: expected a non-empty list")
        if len(raw) > LIMITS["tasks"]:
            raise ValueError(f"tasks: at most {LIMITS['tasks']} tasks per file, got {len(raw)}")
        tasks = tuple(_parse_task(t, f"tasks[{i}]", image_size) for i, t in enumerate(raw))
        seen: dict[str, int] = {}
        for i, t in enumerate(tasks):
            if t.name in seen:
                raise ValueError(f"tasks[{i}].name: duplicate name {t.name!r} (also tasks[{seen[t.name]}])")
            seen[t.name] = i
    except ValueError as exc:
        raise InputError(f"{source}: {exc}") from None
    return TaskSuite(Path(source).stem, image_size, tasks, description)


def load_tasks(spec: str | Path) -> TaskSuite:
    """A built-in suite by name (``BUILTIN_SUITES``) or a task file path."""
    path = TASKS_DIR / f"{spec}.json" if str(spec) in BUILTIN_SUITES else Path(spec)
    if not path.is_file():
        raise InputError(
            f"tasks: {str(spec)!r} is neither a built-in suite ({', '.join(BUILTIN_SUITES)}) nor a file"
        )
    size = path.stat().st_size
    if size > LIMITS["file_bytes"]:
        raise InputError(f"{path.name}: {size} bytes, more than a task file may hold ({LIMITS['file_bytes']})")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); a task file is JSON") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path.name}: not valid JSON: {exc}") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a task file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the task file ({exc.strerror or exc})") from None
    suite = parse_tasks(data, path.name)
    for i, task in enumerate(suite.tasks):  # a file runs as written (a request may override steps)
        if task.steps > LIMITS["steps"]:
            raise InputError(f"{path.name}: tasks[{i}].steps: expected an integer <= {LIMITS['steps']}, got {task.steps}")
    return TaskSuite(str(spec) if str(spec) in BUILTIN_SUITES else path.stem, suite.image_size,
                     suite.tasks, suite.description)


def first_tasks(suite: TaskSuite, repeats: int, limit: int | None) -> TaskSuite:
    """The checks of a run's ``--repeats`` (>= 1) and ``--limit`` (>= 1, or None: every
    task), and the suite cut to its first ``limit`` tasks. A bad value is a ``ValueError``
    naming the option."""
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    if limit is None:
        return suite
    if limit < 1:
        raise ValueError(f"limit: expected >= 1, got {limit}")
    return TaskSuite(suite.name, suite.image_size, suite.tasks[:limit], suite.description)
