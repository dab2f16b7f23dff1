"""The tasks of the tracking suites ``track`` and ``track_tune`` (drawn by
``python -m vfmpc.eval.make_suites``; see its docstring for what they cover).

Task ``i`` of a suite is of kind ``KINDS[i % 6]``, shape ``SHAPES[i % 4]`` (two-point tasks
turn an elongated box or a T) and colour class ``COLOURS[(i // 4) % 4]``, so the first 16
tasks hold every shape in every colour class; robot ``i % 10``. Distractors, masses,
proportions and the designated points are drawn at random.
"""
from __future__ import annotations

import colorsys
import math
from typing import Any

import numpy as np

KINDS = ("push", "hide", "sweep", "push", "hide", "rotate")
SHAPES = ("box", "cylinder", "L", "T")
COLOURS = ("bright", "dark", "grey", "low_contrast")
# The rgba of the table top and of the bin walls (sim/assets/push_scene.xml): the backgrounds
# a low-contrast object is close to.
TABLE_RGB = np.array([0.42, 0.42, 0.44])
WALL_RGB = np.array([0.62, 0.6, 0.56])
STEPS = 15
IMAGE_SIZE = 64
_CHECK_SIZE = 256  # segmentation resolution of the visibility checks


def _colour(rng: np.random.Generator, kind: str) -> np.ndarray:
    """An rgb colour of a colour class."""
    u = rng.uniform
    if kind == "bright":
        return np.array(colorsys.hsv_to_rgb(u(0, 1), u(0.55, 1.0), u(0.8, 1.0)))
    if kind == "dark":
        return np.array(colorsys.hsv_to_rgb(u(0, 1), u(0.2, 1.0), u(0.1, 0.3)))
    if kind == "grey":
        while True:  # clearly off the table's and the walls' grey (low_contrast is for that)
            value = u(0.08, 0.95)
            if abs(value - TABLE_RGB.mean()) > 0.1 and abs(value - WALL_RGB.mean()) > 0.08:
                break
        rgb = np.array(colorsys.hsv_to_rgb(u(0, 1), u(0.0, 0.12), value))
        return rgb
    if kind == "low_contrast":
        base = TABLE_RGB if rng.random() < 0.6 else WALL_RGB
        step = rng.normal(size=3)
        return np.clip(base + u(0.05, 0.1) * step / np.linalg.norm(step), 0.0, 1.0)
    raise ValueError(f"colour: unknown colour class {kind!r}")


def _size(rng: np.random.Generator, shape: str, elongated: bool) -> list[float]:
    u = rng.uniform
    if shape == "box":
        short = u(0.013, 0.03)
        aspect = u(2.2, 3.5) if elongated else u(1.0, 3.0)
        long_ = min(short * aspect, 0.065)
        hx, hy = (long_, short) if elongated or rng.random() < 0.5 else (short, long_)
        return [hx, hy, u(0.012, 0.03)]
    if shape == "cylinder":
        return [u(0.018, 0.04), u(0.012, 0.03)]
    t = u(0.011, 0.017)
    return [u(0.035, 0.055), u(0.035, 0.052), t, u(0.012, 0.025)]


def top_rectangles(shape: str, size: list[float]) -> list[tuple[float, float, float, float]]:
    """The top face as (cx, cy, hx, hy) rectangles in the object frame (a cylinder: one
    (0, 0, r, r) entry, read as a disk)."""
    from vfmpc.sim import objects as lib

    if shape == "cylinder":
        return [(0.0, 0.0, size[0], size[0])]
    return [(float(p.pos[0]), float(p.pos[1]), float(p.size[0]), float(p.size[1]))
            for p in lib.parts(shape, np.asarray(size))]


def _inside(shape: str, rects: list, point: np.ndarray) -> bool:
    if shape == "cylinder":
        return bool(np.linalg.norm(point) <= rects[0][2])
    return any(abs(point[0] - cx) <= hx and abs(point[1] - cy) <= hy for cx, cy, hx, hy in rects)


def edge_distance(shape: str, size: list[float], point: np.ndarray) -> float:
    """Distance (metres) from a top-face point to the face's outline (0 outside)."""
    rects = top_rectangles(shape, size)
    point = np.asarray(point, np.float64)
    if not _inside(shape, rects, point):
        return 0.0
    if shape == "cylinder":
        return float(rects[0][2] - np.linalg.norm(point))
    angles = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    rays = np.stack([np.cos(angles), np.sin(angles)], 1)
    for r in np.arange(0.0005, 0.1, 0.0005):
        if not all(_inside(shape, rects, point + r * d) for d in rays):
            return float(r)
    return 0.1


def _designated_point(rng: np.random.Generator, shape: str, size: list[float], near_edge: bool) -> list[float]:
    """A top-face point 3-6 mm inside an edge, or anywhere at least 5 mm inside."""
    rects = top_rectangles(shape, size)
    lo, hi = (0.003, 0.006) if near_edge else (0.005, 1.0)
    extent = max(max(abs(cx) + hx, abs(cy) + hy) for cx, cy, hx, hy in rects)
    while True:
        point = rng.uniform(-extent, extent, 2)
        if lo <= edge_distance(shape, size, point) <= hi:
            return [round(float(v), 4) for v in point]


def _distractors(rng: np.random.Generator, rgb: np.ndarray, pos: np.ndarray, radius: float,
                 direction: np.ndarray, pusher: np.ndarray) -> list[dict[str, Any]]:
    """Half the time a distractor of the target's own colour 1-3 cm beside the push line;
    else (or as well) a random one elsewhere."""
    from vfmpc.eval.make_suites import _object_dict
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import BIN_HALF

    placed = [(pos, radius), (pusher, 0.02)]
    out = []
    wanted = []
    if rng.random() < 0.5:
        wanted.append("beside")
    if rng.random() < 0.6:
        wanted.append("anywhere")
    normal = np.array([-direction[1], direction[0]])
    for where in wanted:
        shape = str(rng.choice(SHAPES))
        size = _size(rng, shape, elongated=False)
        r = lib.footprint_radius(shape, np.asarray(size))
        colour = rgb if where == "beside" else _colour(rng, str(rng.choice(COLOURS)))
        for _ in range(200):
            if where == "beside":
                side = 1.0 if rng.random() < 0.5 else -1.0
                centre = pos + side * (radius + r + rng.uniform(0.01, 0.03)) * normal \
                    + rng.uniform(-0.01, 0.04) * direction
            else:
                lim = BIN_HALF - r - 0.01
                centre = rng.uniform(-lim, lim, 2)
            lim = BIN_HALF - r - 0.005
            if np.all(np.abs(centre) <= lim) and all(np.linalg.norm(centre - p) > q + r + 0.008 for p, q in placed):
                sampled = lib.SampledObject(shape, np.asarray(size), np.append(colour, 1.0),
                                            float(rng.uniform(0.05, 0.3)), float(rng.uniform(0.4, 1.0)))
                out.append(_object_dict(sampled, centre, float(rng.uniform(-math.pi, math.pi))))
                placed.append((centre, r))
                break
    return out


def hidden(env: Any, designated: list[dict], size: int = _CHECK_SIZE) -> list[bool]:
    """Per designated point: is something else than its object seen at its true pixel?"""
    seg = env.render_segmentation(size)
    out = []
    for p in designated:
        pixel = env.project(env.body_point(p["object"], p["local"])[None], size=size)[0]
        r, c = np.clip(np.round(pixel).astype(int), 0, size - 1)
        out.append(bool(seg[r, c] != p["object"]))
    return out


def _servo_hides(env: Any, task: dict[str, Any]) -> tuple[int, bool]:
    """Push ``task`` with the ground-truth servo: (steps with a hidden point, the points are
    visible again at the end)."""
    from vfmpc.control import OracleTracker, Servo
    from vfmpc.eval.tasks import parse_tasks

    parsed = parse_tasks({"image_size": IMAGE_SIZE, "tasks": [task]}).tasks[0]
    obs, _ = env.reset(seed=parsed.seed, options={"scene": parsed.scene()})
    start, goals = parsed.resolve(env, IMAGE_SIZE)
    servo = Servo()
    servo.reset(env, obs, start, goals, OracleTracker(parsed.designated, IMAGE_SIZE))
    count, last = 0, False
    for _ in range(parsed.steps):
        obs, _, _, truncated, _ = env.step(servo.act(env, obs))
        last = any(hidden(env, task["designated"]))
        count += int(last)
        if truncated:
            break
    return count, not last


def track_task(env: Any, rng: np.random.Generator, index: int) -> dict[str, Any]:
    """Task ``index`` of a tracking suite (see the module docstring)."""
    from vfmpc.eval.make_suites import _footprint_gap, _object_dict, _pixel_offset_along, _unoccluded
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_LIMIT, PUSHER_RADIUS

    kind = KINDS[index % len(KINDS)]
    colour_class = COLOURS[(index // 4) % len(COLOURS)]
    while True:
        shape = SHAPES[index % len(SHAPES)]
        if kind == "rotate":
            shape = "box" if rng.random() < 0.5 else "T"
        size = _size(rng, shape, elongated=kind == "rotate")
        rgb = _colour(rng, colour_class)
        half = lib.footprint_half_extents(shape, np.asarray(size))
        radius = lib.footprint_radius(shape, np.asarray(size))
        yaw = float(rng.uniform(-math.pi, math.pi))
        low_contrast_wall = colour_class == "low_contrast" and np.linalg.norm(rgb - WALL_RGB) < 0.15
        if low_contrast_wall:  # in front of the far wall, whose colour it nearly has
            pos = np.array([rng.uniform(-0.08, 0.08), rng.uniform(0.17 - radius - 0.045, 0.17 - radius - 0.02)])
        else:
            pos = rng.uniform(-0.07, 0.07, 2)
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        if kind == "rotate":
            rects = top_rectangles(shape, size)
            bar = rects[0]  # the box itself, or the T's bar
            end = 0.8 * bar[2]
            locals_ = [[end, bar[1]], [-end, bar[1]]]
            turn = math.radians(rng.uniform(35.0, 55.0)) * (1 if rng.random() < 0.5 else -1)
            along = bar[2] * rng.uniform(0.55, 0.9)
            gap = rng.uniform(0.03, 0.05) + PUSHER_RADIUS
            # Pushing the +x end towards +y (object frame) turns the object counter-clockwise.
            lower = -size[1] if shape == "box" else bar[1] - bar[3]
            upper = size[1] if shape == "box" else size[1]
            local_pusher = np.array([along, lower - gap] if turn > 0 else [along, upper + gap])
            pusher = pos + rot @ local_pusher
            direction = rot @ np.array([0.0, 1.0 if turn > 0 else -1.0])
        else:
            if kind == "hide":  # away from the camera (+y), the rod between it and the object
                goal_angle = math.pi / 2 + math.radians(rng.uniform(-35.0, 35.0))
            elif kind == "sweep":  # sideways, the rod passing in front of the object
                goal_angle = (0.0 if rng.random() < 0.5 else math.pi) + math.radians(rng.uniform(-20.0, 20.0))
            else:
                goal_angle = float(rng.uniform(-math.pi, math.pi))
            direction = np.array([math.cos(goal_angle), math.sin(goal_angle)])
            if kind == "sweep":
                pusher = pos - rng.uniform(0.05, 0.08) * direction - np.array([0.0, radius + rng.uniform(0.015, 0.035)])
            else:
                behind_angle = goal_angle + math.radians(rng.uniform(-30.0, 30.0))
                pusher = pos - (radius + rng.uniform(0.025, 0.05)) * np.array([math.cos(behind_angle), math.sin(behind_angle)])
            locals_ = [_designated_point(rng, shape, size, near_edge=rng.random() < 0.5)]
        if np.any(np.abs(pusher) > PUSHER_LIMIT) or _footprint_gap(pusher, pos, yaw, half) < PUSHER_RADIUS + 0.006:
            continue
        target = lib.SampledObject(shape, np.asarray(size), np.append(rgb, 1.0), float(rng.uniform(0.05, 0.3)),
                                   float(rng.uniform(0.4, 1.0)))
        objects = [_object_dict(target, pos, yaw)] + _distractors(rng, rgb, pos, radius, direction, pusher)
        scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
        try:
            env.reset(seed=index, options={"scene": scene})
        except ValueError:  # an object outside the bin
            continue
        if not _unoccluded(env, scene, index):
            continue
        designated = [{"object": 0, "local": [round(float(v), 4) for v in p]} for p in locals_]
        if any(hidden(env, designated)):
            continue
        starts = [env.project(env.body_point(0, p["local"])[None])[0] for p in designated]
        if kind == "rotate":
            goals, pixels = [], []
            for p in designated:
                local = np.asarray(p["local"])
                turned = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
                world = pos + rot @ turned @ local
                goals.append({"world": [round(float(v), 4) for v in world]})
                pixels.append(env.project(np.append(world, env.body_point(0, p["local"])[2])[None])[0])
            name = f"track{index:02d}_rotate_{'ccw' if turn > 0 else 'cw'}"
        else:
            point = env.body_point(0, designated[0]["local"])
            _, offset = _pixel_offset_along(env, point, direction, float(rng.uniform(4.0, 6.0)))
            goals = [{"offset_px": [round(float(v), 3) for v in offset]}]
            pixels = [starts[0] + offset]
            name = f"track{index:02d}_{kind}"
        if any(np.any(g < 2) or np.any(g > IMAGE_SIZE - 3) for g in pixels + starts):
            continue
        task = {"name": name, "seed": index, "robot": index % 10, "steps": STEPS, "pusher": scene["pusher"],
                "objects": objects, "designated": designated, "goals": goals}
        if kind in ("hide", "sweep"):
            count, seen_again = _servo_hides(env, task)
            if count == 0 or (kind == "sweep" and not seen_again):
                continue
        return task
