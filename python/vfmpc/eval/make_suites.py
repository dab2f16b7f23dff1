"""Generate the built-in task suites (``python -m vfmpc.eval.make_suites``); the JSON files in
``vfmpc/eval/tasks/`` are its committed output, so the suites never change under a user.

``default`` — 10 pushing tasks as in the paper's Table I: one novel object (family "novel":
elongated boxes and T shapes; capsules are left out because a capsule rolls when pushed, and a
point fixed to a rolling body turns away from the camera), a novel distractor elsewhere in the
bin, one designated pixel at the object's top centre and a goal 4–6 px away at 64×64. Every
task is a push the pusher can make: it starts 5–8 cm behind the object's centre relative to
the goal direction (within ±40°), clear of the object, moving straight along the goal
direction it meets the object (at least 4 mm overlap), and the pusher rod hides no part of the
object at the start. Each task uses another camera (robot id 0–9).

``rotate`` — 10 tasks with two designated pixels at the two ends of an elongated novel object
and world-space goals that turn the object 35–55° about its centre; the pusher starts 4–6 cm
from the long side near the end that has to move, on the side the rotation pushes away from.

``tune`` — 10 more tasks built exactly like ``default`` from another seed: choose controller
settings on it, so that ``default`` stays a held-out test.

``mixed`` — 10 pushes built like ``default`` (pusher behind the object, goal 4–6 px away) of
objects of every kind a user may put in the bin: the target is drawn from the train or the
novel family with equal odds (no capsules), its mass from 0.05–0.4 kg and its friction from
0.3–1.0 whatever its family, with one or two distractors drawn the same way.
``mixed_tune`` — 10 more drawn like ``mixed`` from another seed, for choosing checkpoints and
settings (report on ``mixed``).
``track`` and ``track_tune`` — 24 tasks each for the tracking benchmark (``vfmpc track-eval``),
drawn alike from two seeds (choose tracker settings on ``track_tune``, report on ``track``).
They hold what a user's scene holds and what makes tracking hard: every shape a user may
push (box, cylinder, L, T; of any proportions, not only one family's), colours from bright
to dark and grey, some within a few per cent of the table's or the bin walls' colour; in
half the tasks a distractor of the target's own colour 1-3 cm beside it; designated points
off centre, half of them 3-6 mm inside an edge (under a pixel at 64x64); the pusher rod
passing between the camera and the point ("hide": pushing away from the camera, the rod in
front; "sweep": the rod moves across in front of a point), checked by a ground-truth servo
push that hides the point for at least one step; every camera; and two-point tasks that turn
an elongated box or a T about its centre. The task's kind ends its name (``track03_hide``).
``track_occlude_tune`` — 24 tasks for choosing tracker settings against the pusher rod (it has
no held-out twin: report on ``track``): drawn like ``track``'s hide and sweep tasks, but every
target is pale — two in three within a few per cent of the near-white rod's colour, the others
a pale tint — with a distractor of its own colour beside the push, so that the rod passing over the
point looks like the face and a same-coloured face lies next to it.
``track_arrive_tune`` — 24 tasks for choosing tracker settings against the rod *arriving* over
the point (tune only: report on ``track``): hide and sweep pushes alternately, drawn like
``track``'s from a fourth seed (17017) but with the push direction spread wider (hide within
±60° of straight away from the camera, sweep within ±40° of sideways), goals 4–8 px away (the
servo's pushes, which go the whole way in a few steps, then arrive at different speeds), every
shape and every colour class (bright, dark, grey, low contrast and pale), every camera, and the
usual distractors; a ground-truth servo push checks that the rod hides the point at least once.
``track_early_tune`` — 24 tasks for choosing tracker settings against the rod arriving over the
point *early*, before the track has seen the face move (tune only: report on ``track``): drawn
like ``track_arrive_tune``'s from a fifth seed (19017), but the pusher starts 1-3 cm from the
object (hide) or 3-5 cm before it (sweep), and a ground-truth servo push must hide the point
within its first three steps; every shape, every camera, the colour classes of
``track_arrive_tune`` with pale ones (most near the rod's colour) twice as often, two in three
points 3-6 mm inside an edge.
``track_hide_tune`` and ``track_hide`` — 16 tasks each for the pusher rod hiding the point as
it pushes away from the camera, drawn alike from two seeds (choose on ``track_hide_tune``,
report on ``track_hide``): hide pushes only (within ±25° of straight away from the camera),
the rod standing in front of a part of the target from the start — not over the point, 7×7
render pixels around it seen — and a ground-truth servo push hiding the point for 1-3 steps
and showing it again; three in four targets a long dark navy box (aspect 2.2-3.5, the long
side at most 6.5 cm), the fourth a grey L with a grey L beside the push; every camera.
``track_rest_tune`` and ``track_rest`` — 16 tasks each with the pusher rod resting against a
dull face, drawn alike from two seeds (choose on ``track_rest_tune``, report on ``track_rest``):
one grey or dull (greyish, dim) box, cylinder, L or T, the rod 0.5-2 mm from its outline on any
side (touching, to the camera's eye, at 64x64), a point anywhere on the top face (half of them
3-6 mm inside an edge), one task in three with two points on it, every camera; the goal lies
4-8 px along the push into the object. ``--pushes still`` is their static-jitter test: a still
scene whose rod rests against the face must give a still estimate.
``track_turn_tune`` and ``track_turn`` — 24 tasks each of long one-way pushes that keep turning
the object (``vfmpc track-eval --pushes straight``), drawn alike from two seeds (choose on
``track_turn_tune``, report on ``track_turn``): boxes of many aspects, L, T and cylinders, every
colour class, every camera, points near the centre (a cylinder's within 2 mm: its turn is
unseen), anywhere inside or near an edge, single objects and clutter; the pusher starts 1-4 cm
from the object on any side, and two ``StraightPush`` check pushes must both turn the target
more than a radian and keep the point in the image.
``track_fastturn_tune`` and ``track_fastturn`` — 24 tasks each of fast turns of L and T shapes
under one-way pushes (``--pushes straight``), drawn alike from two seeds (choose on
``track_fastturn_tune``, report on ``track_fastturn``): one L or T, smaller than the other
suites' (bounding box 4.4-9 cm, bars 1.6-2.8 cm thick) and lighter (0.05-0.2 kg, friction
0.3-0.8), so that they turn faster, every colour class
(pale ones too) and camera, the point 2-5 mm inside an edge, half of them also within 8 mm of
an arm's end; the pusher starts 1-4 cm from the object on any side, and two ``StraightPush``
check pushes must both turn it more than 1.2 rad in the 15 steps, 0.15 rad in one step at
least, and keep the point in the image.
"""
from __future__ import annotations

import argparse
import colorsys
import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from vfmpc.control.tracking import ROD_RGB as TRACKER_ROD_RGB
from vfmpc.eval.tasks import TASKS_DIR, parse_tasks
from vfmpc.files import write_json_atomic

IMAGE_SIZE = 64
STEPS = 15
SUITE_SEEDS = {"default": 2017, "rotate": 5017, "tune": 7017, "mixed": 9017, "mixed_tune": 11017,
               # The tracking suites' seeds were taken before the mixed ones; their generator differs.
               "track": 9017, "track_tune": 11017,
               # Seeds neither tracking suite nor the third check draw (13017) used.
               "track_occlude_tune": 15017, "track_arrive_tune": 17017, "track_early_tune": 19017,
               # (21017 drew the stress variants of the early-arrival work)
               "track_turn_tune": 23017, "track_turn": 25017,
               "track_hide_tune": 27017, "track_hide": 29017,
               # the same seeds drive a different generator: the draws share no scene
               "track_fastturn_tune": 27017, "track_fastturn": 29017,
               "track_rest_tune": 31017, "track_rest": 33017}
# Suites built by _push_task (the others by _rotate_task or, the tracking suites, their own),
# and those of them with mixed objects.
PUSH_SUITES = ("default", "tune", "mixed", "mixed_tune")
MIXED_SUITES = ("mixed", "mixed_tune")
MIXED_MASS = (0.05, 0.4)  # kg
MIXED_FRICTION = (0.3, 1.0)
MIXED_DISTRACTORS = (1, 2)
# Distractor gaps (m) beyond the target's footprint circle and between objects: close enough
# to be clutter in a 0.36 m bin (the default suites' 0.06 + 0.04 seldom leaves room).
MIXED_CLEARANCE = (0.02, 0.015)
TRACK_SUITES = ("track", "track_tune", "track_occlude_tune", "track_arrive_tune", "track_early_tune",
                "track_turn_tune", "track_turn", "track_hide_tune", "track_hide",
                "track_fastturn_tune", "track_fastturn", "track_rest_tune", "track_rest")
HIDE_SUITES = ("track_hide_tune", "track_hide")
TURN_SUITES = ("track_turn_tune", "track_turn")
FASTTURN_SUITES = ("track_fastturn_tune", "track_fastturn")
REST_SUITES = ("track_rest_tune", "track_rest")
TRACK_TASKS = 24
OCCLUDE_TASKS = 24
# track_arrive_tune: task i is hide or sweep (i % 2), shape TRACK_SHAPES[(i // 2) % 4], colour
# class ARRIVE_COLOURS[(i // 2) % 5]; its push directions and goal distances spread wider.
ARRIVE_COLOURS = ("bright", "dark", "grey", "low_contrast", "pale")
ARRIVE_HIDE_SPREAD = 60.0  # degrees either side of straight away from the camera (track: 35)
ARRIVE_SWEEP_SPREAD = 40.0  # degrees either side of sideways (track: 20)
ARRIVE_GOAL_PX = (4.0, 8.0)  # goal distance at 64x64 (track: 4-6)
# track_early_tune: as track_arrive_tune, colour class EARLY_COLOURS[(i // 2) % 6], the pusher
# near the object and the rod over the point within EARLY_STEPS steps of the servo's push.
EARLY_COLOURS = ("bright", "dark", "pale", "grey", "low_contrast", "pale")
EARLY_HIDE_GAP = (0.01, 0.03)  # metres from the object's footprint circle to the pusher (track: 2.5-5 cm)
EARLY_SWEEP_RUN = (0.03, 0.05)  # metres the sweeping pusher starts before the object (track: 5-8 cm)
EARLY_STEPS = 3
# track_turn(_tune): task i has shape TURN_SHAPES[i % 8], colour class TURN_COLOURS[(i // 2) % 5],
# point kind TURN_POINTS[i % 3] and distractors on odd i only; robot i % 10.
TURN_SHAPES = ("box", "L", "T", "box", "cylinder", "T", "L", "box")
TURN_COLOURS = ("bright", "dark", "grey", "low_contrast", "pale")
TURN_POINTS = ("centre", "off_centre", "edge")
TURN_MIN = 1.0  # radians the target must turn under each check push
TURN_CHECK_SEEDS = (0, 1)  # StraightPush seeds of the check pushes (track-eval draws its own)
TURN_GAP = (0.01, 0.04)  # metres from the object's footprint circle to the pusher
# track_hide(_tune): hide pushes only (the rod between the camera and the point, pushing away
# from it), the rod standing in front of a part of the target from the start (not over the
# point), servo-checked to hide the point for 1-3 steps and show it again; three in four
# tasks a long dark navy box (aspect 2-3.5), the fourth a grey L with a grey L beside the push.
HIDE_TASKS = 16
HIDE_STEPS = (1, 3)
HIDE_SPREAD = 25.0  # degrees either side of straight away from the camera
# track_fastturn(_tune): task i has shape FASTTURN_SHAPES[i % 2], colour class
# FASTTURN_COLOURS[(i // 2) % 5], point kind FASTTURN_POINTS[(i // 2) % 2], robot i % 10; a
# single object, smaller than track_turn's L and T (they turn faster), the point 2-5 mm inside
# an edge (near an arm's end: within FASTTURN_ARM_END of the far end of a bar).
FASTTURN_SHAPES = ("L", "T")
FASTTURN_COLOURS = ("bright", "pale", "dark", "grey", "low_contrast")
FASTTURN_POINTS = ("edge", "arm_end")
FASTTURN_EDGE = (0.002, 0.005)  # metres inside the outline
FASTTURN_ARM_END = 0.008  # metres from a bar's far end
FASTTURN_MIN = 1.2  # radians each check push must turn the target
FASTTURN_STEP = 0.15  # radians the fastest step of each check push must turn it
# track_rest(_tune): task i has shape TRACK_SHAPES[i % 4], colour class REST_COLOURS[(i // 4) % 2]
# and two points where i % 3 == 2, robot i % 10; the rod REST_GAP from the object's outline.
REST_TASKS = 16
REST_COLOURS = ("grey", "dull")
REST_GAP = (0.0005, 0.002)  # metres between the rod's surface and the target's outline
REST_POINTS_APART = 0.01  # metres at least between the two points of a two-point task
_CLEARANCE = 0.006  # metres between the pusher rod and the object's footprint at the start


def _footprint_gap(point: np.ndarray, pos: np.ndarray, yaw: float, half: tuple[float, float]) -> float:
    """Distance from ``point`` to an object's (yawed) footprint box."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = point - pos
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    outside = np.maximum(np.abs(local) - np.asarray(half), 0.0)
    return float(np.linalg.norm(outside))


def _object_dict(sampled: Any, pos: np.ndarray, yaw: float) -> dict[str, Any]:
    return {
        "shape": sampled.shape,
        "size": [round(float(v), 4) for v in sampled.size],
        "pos": [round(float(v), 4) for v in pos],
        "yaw": round(float(yaw), 4),
        "rgba": [round(float(v), 3) for v in sampled.rgba],
        "mass": round(float(sampled.mass), 3),
        "friction": round(float(sampled.friction), 3),
    }


def _sample_target(rng: np.random.Generator, elongated: bool) -> Any:
    from vfmpc.sim import objects as lib

    while True:
        sampled = lib.sample_object(rng, "novel")
        if sampled.shape == "capsule":
            continue
        if elongated and sampled.shape != "box":
            continue
        return sampled


def _sample_mixed(rng: np.random.Generator) -> Any:
    """A train- or novel-family object (equal odds, no capsules) with a mass and friction drawn
    from the mixed suites' ranges."""
    from vfmpc.sim import objects as lib

    while True:
        sampled = lib.sample_object(rng, "train" if rng.random() < 0.5 else "novel")
        if sampled.shape != "capsule":
            return dataclasses.replace(sampled, mass=float(rng.uniform(*MIXED_MASS)),
                                       friction=float(rng.uniform(*MIXED_FRICTION)))


def _sample_novel(rng: np.random.Generator) -> Any:
    return _sample_target(rng, elongated=False)


def _distractor(rng: np.random.Generator, avoid: list[tuple[np.ndarray, float]],
                sample: Any = _sample_novel, gap: float = 0.04) -> tuple[Any, np.ndarray, float] | None:
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import BIN_HALF

    sampled = sample(rng)
    radius = lib.footprint_radius(sampled.shape, sampled.size)
    for _ in range(200):
        lim = BIN_HALF - radius - 0.01
        pos = rng.uniform(-lim, lim, 2)
        if all(np.linalg.norm(pos - p) > radius + r + gap for p, r in avoid):
            return sampled, pos, float(rng.uniform(-math.pi, math.pi))
    return None


def _visible(env: Any, obj: int, pixel: np.ndarray, size: int = 256) -> bool:
    """The object is what the camera sees at (and right around) the designated pixel."""
    seg = env.render_segmentation(size)
    centre = (pixel + 0.5) * (size / IMAGE_SIZE) - 0.5
    r, c = np.round(centre).astype(int)
    window = seg[max(r - 3, 0) : r + 4, max(c - 3, 0) : c + 4]
    return window.size > 0 and bool(np.all(window == obj))


def _unoccluded(env: Any, scene: dict[str, Any], index: int, size: int = 256) -> bool:
    """The pusher rod hides no part of the target at the start: the target covers as many
    pixels as it does with the pusher parked in the far corner (``env`` is left reset to
    ``scene``)."""
    from vfmpc.sim.scene import PUSHER_LIMIT

    visible = int((env.render_segmentation(size) == 0).sum())
    target = np.asarray(scene["objects"][0]["pos"])
    corners = [np.array([sx, sy]) * PUSHER_LIMIT for sx in (-1, 1) for sy in (-1, 1)]
    far = max(corners, key=lambda c: float(np.linalg.norm(c - target)))
    env.reset(seed=index, options={"scene": {**scene, "pusher": far.tolist()}})
    alone = int((env.render_segmentation(size) == 0).sum())
    env.reset(seed=index, options={"scene": scene})
    return visible >= alone


def _placed_unoccluded(env: Any, scene: dict[str, Any], index: int) -> bool:
    """``env`` reset to ``scene`` (seed ``index``), which fits in the bin and whose target the
    pusher rod does not hide at the start (``_unoccluded``)."""
    try:
        env.reset(seed=index, options={"scene": scene})
    except ValueError:  # an object outside the bin
        return False
    return _unoccluded(env, scene, index)


def _pixel_offset_along(env: Any, point: np.ndarray, direction: np.ndarray, pixels: float) -> tuple[float, np.ndarray]:
    """World distance along ``direction`` (table plane) that moves ``point``'s pixel by
    ``pixels``, and the resulting pixel offset."""
    start = env.project(point[None])[0]
    lo, hi = 0.0, 0.2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        moved = env.project((point + mid * np.append(direction, 0.0))[None])[0]
        if np.linalg.norm(moved - start) < pixels:
            lo = mid
        else:
            hi = mid
    moved = env.project((point + hi * np.append(direction, 0.0))[None])[0]
    return hi, moved - start


def _place(env: Any, rng: np.random.Generator, index: int, target: Any, pos: np.ndarray, yaw: float,
           half: tuple[float, float], pusher: np.ndarray, sample: Any = _sample_novel,
           distractors: int = 1, clearance: tuple[float, float] = (0.06, 0.04)) -> dict[str, Any] | None:
    """The scene of a candidate task (target, ``distractors`` others drawn by ``sample``, the
    pusher), with ``env`` reset to it; None when the pusher is out of range or touches the
    target. A distractor keeps ``clearance[0]`` + ``clearance[1]`` metres from the target's
    footprint circle and ``clearance[1]`` from the others; where it does not fit in 200 draws it
    is left out (with the default clearance most ``default`` and ``tune`` tasks have none)."""
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_LIMIT, PUSHER_RADIUS

    if np.any(np.abs(pusher) > PUSHER_LIMIT):
        return None
    if _footprint_gap(pusher, pos, yaw, half) < PUSHER_RADIUS + _CLEARANCE:
        return None
    objects = [_object_dict(target, pos, yaw)]
    avoid = [(pos, lib.footprint_radius(target.shape, target.size) + clearance[0]), (pusher, 0.03)]
    for _ in range(distractors):
        extra = _distractor(rng, avoid, sample, clearance[1])
        if extra is not None:
            objects.append(_object_dict(*extra))
            avoid.append((extra[1], lib.footprint_radius(extra[0].shape, extra[0].size)))
    scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
    env.reset(seed=index, options={"scene": scene})
    if not _unoccluded(env, scene, index):
        return None
    return scene


def _push_task(env: Any, rng: np.random.Generator, index: int, mixed: bool = False) -> dict[str, Any]:
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_RADIUS

    sample = _sample_mixed if mixed else _sample_novel
    while True:
        target = sample(rng)
        pos = rng.uniform(-0.06, 0.06, 2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        half = lib.footprint_half_extents(target.shape, target.size)
        goal_angle = float(rng.uniform(-math.pi, math.pi))
        direction = np.array([math.cos(goal_angle), math.sin(goal_angle)])
        behind_angle = goal_angle + math.radians(rng.uniform(-40.0, 40.0))
        behind = 0.05 + 0.03 * rng.random()
        pusher = pos - behind * np.array([math.cos(behind_angle), math.sin(behind_angle)])
        # A push the pusher can make: moving straight along the goal direction it meets the
        # object (an elongated object seen from its long side can otherwise slip past).
        path = [pusher + d * direction for d in np.linspace(0.0, 0.1, 41)]
        if min(_footprint_gap(p, pos, yaw, half) for p in path) > PUSHER_RADIUS - 0.004:
            continue
        distractors = int(rng.integers(MIXED_DISTRACTORS[0], MIXED_DISTRACTORS[1] + 1)) if mixed else 1
        scene = _place(env, rng, index, target, pos, yaw, half, pusher, sample, distractors,
                       MIXED_CLEARANCE if mixed else (0.06, 0.04))
        if scene is None:
            continue
        point = env.body_point(0, [0.0, 0.0])
        start = env.project(point[None])[0]
        if not _visible(env, 0, start):
            continue
        distance_px = float(rng.uniform(4.0, 6.0))
        _, offset = _pixel_offset_along(env, point, direction, distance_px)
        goal = start + offset
        if np.any(goal < 2) or np.any(goal > IMAGE_SIZE - 3):
            continue
        return {
            "name": f"push{index:02d}",
            "seed": index,
            "robot": scene["robot"],
            "steps": STEPS,
            "pusher": scene["pusher"],
            "objects": scene["objects"],
            "designated": [{"object": 0, "local": [0.0, 0.0]}],
            "goals": [{"offset_px": [round(float(v), 3) for v in offset]}],
        }


def _rotate_task(env: Any, rng: np.random.Generator, index: int) -> dict[str, Any]:
    from vfmpc.sim import objects as lib

    while True:
        target = _sample_target(rng, elongated=True)
        pos = rng.uniform(-0.05, 0.05, 2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        hx, hy = lib.footprint_half_extents(target.shape, target.size)
        end = 0.8 * hx
        turn = math.radians(rng.uniform(35.0, 55.0)) * (1 if rng.random() < 0.5 else -1)
        axis = np.array([math.cos(yaw), math.sin(yaw)])
        normal = np.array([-math.sin(yaw), math.cos(yaw)])
        # Turning by +turn moves the +x end along +normal; push that end from the other side.
        side = 1.0 if turn > 0 else -1.0
        along = hx * rng.uniform(0.55, 0.9)
        gap = hy + rng.uniform(0.04, 0.06)
        pusher = pos + along * axis - side * gap * normal
        scene = _place(env, rng, index, target, pos, yaw, (hx, hy), pusher)
        if scene is None:
            continue
        locals_ = [[end, 0.0], [-end, 0.0]]
        starts = [env.project(env.body_point(0, p)[None])[0] for p in locals_]
        if not all(_visible(env, 0, s) for s in starts):
            continue
        c, s = math.cos(yaw + turn), math.sin(yaw + turn)
        goals = []
        for lx, _ in locals_:
            world = pos + lx * np.array([c, s])
            goals.append({"world": [round(float(v), 4) for v in world]})
        pixel_goals = [env.project(np.append(g["world"], env.body_point(0, p)[2])[None])[0] for g, p in zip(goals, locals_)]
        if any(np.any(g < 2) or np.any(g > IMAGE_SIZE - 3) for g in pixel_goals):
            continue
        return {
            "name": f"rot{index:02d}{'ccw' if turn > 0 else 'cw'}",
            "seed": index,
            "robot": scene["robot"],
            "steps": STEPS,
            "pusher": scene["pusher"],
            "objects": scene["objects"],
            "designated": [{"object": 0, "local": [round(float(v), 4) for v in p]} for p in locals_],
            "goals": goals,
        }



# -- the tracking suites ------------------------------------------------------------------------
# Task i of a tracking suite is of kind TRACK_KINDS[i % 6], shape TRACK_SHAPES[i % 4] (two-point
# tasks turn an elongated box or a T) and colour class TRACK_COLOURS[(i // 4) % 4], so the first
# 16 tasks hold every shape in every colour class; robot i % 10. Distractors, masses,
# proportions and the designated points are drawn at random.
TRACK_KINDS = ("push", "hide", "sweep", "push", "hide", "rotate")
TRACK_SHAPES = ("box", "cylinder", "L", "T")
TRACK_COLOURS = ("bright", "dark", "grey", "low_contrast")
# The rgba of the table top and of the bin walls (sim/assets/push_scene.xml): the backgrounds
# a low-contrast object is close to.
TABLE_RGB = np.array([0.42, 0.42, 0.44])
WALL_RGB = np.array([0.62, 0.6, 0.56])
ROD_RGB = np.array(TRACKER_ROD_RGB)  # the pusher rod's, as the tracker knows it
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
    if kind == "pale":  # two in three within a few per cent of the rod's colour, else a pale tint
        if rng.random() < 2 / 3:
            step = rng.normal(size=3)
            return np.clip(ROD_RGB + u(0.0, 0.07) * step / np.linalg.norm(step), 0.0, 1.0)
        return np.array(colorsys.hsv_to_rgb(u(0, 1), u(0.0, 0.25), u(0.75, 1.0)))
    if kind == "dull":  # a greyish, dim colour: a faint tint of little contrast in shading
        return np.array(colorsys.hsv_to_rgb(u(0, 1), u(0.12, 0.35), u(0.25, 0.6)))
    if kind == "navy":  # a dark, clearly blue face: the long boxes of the hide suites
        return np.array(colorsys.hsv_to_rgb(u(0.58, 0.7), u(0.5, 0.9), u(0.15, 0.35)))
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
                 direction: np.ndarray, pusher: np.ndarray, beside: bool = False,
                 beside_shape: str | None = None) -> list[dict[str, Any]]:
    """Half the time (always with ``beside``) a distractor of the target's own colour 1-3 cm
    beside the push line (of shape ``beside_shape`` if given); else (or as well) a random one
    elsewhere."""
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import BIN_HALF

    placed = [(pos, radius), (pusher, 0.02)]
    out = []
    wanted = []
    if rng.random() < 0.5 or beside:
        wanted.append("beside")
    if rng.random() < 0.6:
        wanted.append("anywhere")
    normal = np.array([-direction[1], direction[0]])
    for where in wanted:
        shape = str(rng.choice(TRACK_SHAPES))
        if where == "beside" and beside_shape is not None:
            shape = beside_shape
        size = _size(rng, shape, elongated=False)
        r = lib.footprint_radius(shape, np.asarray(size))
        colour = rgb if where == "beside" else _colour(rng, str(rng.choice(TRACK_COLOURS)))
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


def _servo_hides(env: Any, task: dict[str, Any]) -> tuple[int, bool, int | None]:
    """Push ``task`` with the ground-truth servo: (steps with a hidden point, the points are
    visible again at the end, the first step that hides one or None)."""
    from vfmpc.control import OracleTracker, Servo
    from vfmpc.eval.tasks import parse_tasks

    parsed = parse_tasks({"image_size": IMAGE_SIZE, "tasks": [task]}).tasks[0]
    obs, _ = env.reset(seed=parsed.seed, options={"scene": parsed.scene()})
    start, goals = parsed.resolve(env, IMAGE_SIZE)
    servo = Servo()
    servo.reset(env, obs, start, goals, OracleTracker(parsed.designated, IMAGE_SIZE))
    count, last, first = 0, False, None
    for step in range(1, parsed.steps + 1):
        obs, _, _, truncated, _ = env.step(servo.act(env, obs))
        last = any(hidden(env, task["designated"]))
        count += int(last)
        if last and first is None:
            first = step
        if truncated:
            break
    return count, not last, first


@dataclasses.dataclass(frozen=True)
class _TrackPlan:
    """What task ``index`` of a tracking suite is to be and how it is drawn (``_track_plan``)."""

    kind: str  # push, hide, sweep or rotate
    colour_class: str
    shape: str | None  # None: drawn for each try (a two-point task turns an elongated box or a T)
    elongated: bool
    hide_spread: float  # degrees a hide push may turn from straight away from the camera
    sweep_spread: float  # degrees a sweep may turn from sideways
    goal_px: tuple[float, float]  # goal distance at 64x64
    hide_gap: tuple[float, float]  # metres from the footprint circle to a pusher behind the object
    sweep_run: tuple[float, float]  # metres a sweeping pusher starts before the object
    near_edge: float  # chance that the point lies near an edge
    twin_beside: bool = False  # a distractor of the target's colour beside the push, always
    twin_shape: str | None = None  # of this shape (None: drawn)
    rod_in_front: bool = False  # the rod in front of a part of the target from the start
    hidden_by: int | None = None  # the servo's rod must be over the point within this many steps


def _track_plan(suite: str, index: int) -> _TrackPlan:
    """Task ``index`` of tracking suite ``suite`` (see the module docstring for what each holds)."""
    occlude, arrive, early = suite == "track_occlude_tune", suite == "track_arrive_tune", suite == "track_early_tune"
    wide = arrive or early
    kind = TRACK_KINDS[index % len(TRACK_KINDS)]
    colour_class = TRACK_COLOURS[(index // 4) % len(TRACK_COLOURS)]
    if occlude:
        kind, colour_class = ("hide", "sweep")[index % 2], "pale"
    elif wide:
        colours = ARRIVE_COLOURS if arrive else EARLY_COLOURS
        kind, colour_class = ("hide", "sweep")[index % 2], colours[(index // 2) % len(colours)]
    # (occluding and arriving tasks alternate hide and sweep: each kind meets every shape)
    shape: str | None = TRACK_SHAPES[(index // 2 if occlude or wide else index) % len(TRACK_SHAPES)]
    plan = _TrackPlan(
        kind=kind, colour_class=colour_class, shape=None if kind == "rotate" else shape,
        elongated=kind == "rotate",
        hide_spread=ARRIVE_HIDE_SPREAD if wide else 35.0, sweep_spread=ARRIVE_SWEEP_SPREAD if wide else 20.0,
        goal_px=ARRIVE_GOAL_PX if wide else (4.0, 6.0),
        hide_gap=EARLY_HIDE_GAP if early else (0.025, 0.05), sweep_run=EARLY_SWEEP_RUN if early else (0.05, 0.08),
        near_edge=2 / 3 if early else 0.5, twin_beside=occlude, hidden_by=EARLY_STEPS if early else None)
    if suite in HIDE_SUITES:  # hide pushes of long navy boxes, and of grey L beside grey L
        l_beside = index % 4 == 3
        plan = dataclasses.replace(plan, kind="hide", colour_class="grey" if l_beside else "navy",
                                   shape="L" if l_beside else "box", elongated=not l_beside,
                                   hide_spread=HIDE_SPREAD, twin_beside=l_beside,
                                   twin_shape="L" if l_beside else None, rod_in_front=True)
    return plan


def _track_task(env: Any, rng: np.random.Generator, index: int, plan: _TrackPlan) -> dict[str, Any]:
    """Task ``index`` of a tracking suite, drawn as ``plan`` says."""
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_LIMIT, PUSHER_RADIUS

    kind = plan.kind
    while True:
        shape = plan.shape if plan.shape is not None else "box" if rng.random() < 0.5 else "T"
        size = _size(rng, shape, elongated=plan.elongated)
        rgb = _colour(rng, plan.colour_class)
        half = lib.footprint_half_extents(shape, np.asarray(size))
        radius = lib.footprint_radius(shape, np.asarray(size))
        yaw = float(rng.uniform(-math.pi, math.pi))
        low_contrast_wall = plan.colour_class == "low_contrast" and np.linalg.norm(rgb - WALL_RGB) < 0.15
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
                goal_angle = math.pi / 2 + math.radians(rng.uniform(-plan.hide_spread, plan.hide_spread))
            elif kind == "sweep":  # sideways, the rod passing in front of the object
                goal_angle = (0.0 if rng.random() < 0.5 else math.pi) + math.radians(rng.uniform(-plan.sweep_spread,
                                                                                                  plan.sweep_spread))
            else:
                goal_angle = float(rng.uniform(-math.pi, math.pi))
            direction = np.array([math.cos(goal_angle), math.sin(goal_angle)])
            if kind == "sweep":
                pusher = pos - rng.uniform(*plan.sweep_run) * direction - np.array([0.0, radius + rng.uniform(0.015, 0.035)])
            else:
                behind_angle = goal_angle + math.radians(rng.uniform(-30.0, 30.0))
                pusher = pos - (radius + rng.uniform(*plan.hide_gap)) * np.array([math.cos(behind_angle), math.sin(behind_angle)])
            locals_ = [_designated_point(rng, shape, size, near_edge=rng.random() < plan.near_edge)]
        if np.any(np.abs(pusher) > PUSHER_LIMIT) or _footprint_gap(pusher, pos, yaw, half) < PUSHER_RADIUS + 0.006:
            continue
        target = lib.SampledObject(shape, np.asarray(size), np.append(rgb, 1.0), float(rng.uniform(0.05, 0.3)),
                                   float(rng.uniform(0.4, 1.0)))
        objects = [_object_dict(target, pos, yaw)] + _distractors(rng, rgb, pos, radius, direction, pusher,
                                                                  beside=plan.twin_beside,
                                                                  beside_shape=plan.twin_shape)
        if plan.twin_beside and (len(objects) < 2 or objects[1]["rgba"] != objects[0]["rgba"]):
            continue  # the same-coloured distractor did not fit beside the push

        scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
        if plan.rod_in_front:  # but not over the point
            try:
                env.reset(seed=index, options={"scene": scene})
            except ValueError:  # an object outside the bin
                continue
            if _unoccluded(env, scene, index):
                continue
        elif not _placed_unoccluded(env, scene, index):
            continue
        designated = [{"object": 0, "local": [round(float(v), 4) for v in p]} for p in locals_]
        if any(hidden(env, designated)) or (plan.rod_in_front and not _visible(env, 0, env.project(
                env.body_point(0, designated[0]["local"])[None])[0])):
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
            _, offset = _pixel_offset_along(env, point, direction, float(rng.uniform(*plan.goal_px)))
            goals = [{"offset_px": [round(float(v), 3) for v in offset]}]
            pixels = [starts[0] + offset]
            name = f"track{index:02d}_{kind}"
        if any(np.any(g < 2) or np.any(g > IMAGE_SIZE - 3) for g in pixels + starts):
            continue
        task = {"name": name, "seed": index, "robot": index % 10, "steps": STEPS, "pusher": scene["pusher"],
                "objects": objects, "designated": designated, "goals": goals}
        if kind in ("hide", "sweep"):
            count, seen_again, first = _servo_hides(env, task)
            if count == 0 or (kind == "sweep" and not seen_again):
                continue
            if plan.hidden_by is not None and first > plan.hidden_by:
                continue
            if plan.rod_in_front and not (HIDE_STEPS[0] <= count <= HIDE_STEPS[1] and seen_again):
                continue
        return task


class TurnCheck(NamedTuple):
    """What a straight check push did to the target."""

    turned: float  # radians it turned, accumulated step by step (absolute value of the signed sum)
    largest_step: float  # radians of its largest turn in one step
    inside: bool  # every designated point stayed inside the image


def straight_turns(env: Any, task: dict[str, Any], seed: int) -> TurnCheck:
    """Push ``task`` with ``StraightPush(seed)`` (no rendering) and say how the target turned."""
    from vfmpc.control import StraightPush
    from vfmpc.eval.tasks import parse_tasks

    parsed = parse_tasks({"image_size": IMAGE_SIZE, "tasks": [task]}).tasks[0]
    obs, _ = env.reset(seed=parsed.seed, options={"scene": parsed.scene()})
    start, goals = parsed.resolve(env, IMAGE_SIZE)
    push = StraightPush(parsed.designated[0].object, seed=seed)
    push.reset(env, obs, start, goals)
    yaw = env.object_pose(0)[2]
    turned, largest, inside = 0.0, 0.0, True
    for _ in range(parsed.steps):
        env.advance(push.act(env, obs))
        now = env.object_pose(0)[2]
        step = math.remainder(now - yaw, 2 * math.pi)
        turned += step
        largest = max(largest, abs(step))
        yaw = now
        for p in parsed.designated:
            pixel = env.project(env.body_point(p.object, p.local)[None])[0]
            inside &= bool(np.all(pixel >= 1) and np.all(pixel <= IMAGE_SIZE - 2))
    return TurnCheck(abs(turned), largest, inside)


def _turn_point(rng: np.random.Generator, shape: str, size: list[float], kind: str) -> list[float]:
    """A top-face point: near the centre (a cylinder's within 2 mm, whose turn is unseen; a
    box's within 8 mm; an L's or T's the deepest inside of 200 drawn), anywhere 5 mm inside,
    or 3-6 mm inside an edge."""
    if kind == "edge" and shape != "cylinder":
        return _designated_point(rng, shape, size, near_edge=True)
    if kind == "off_centre" and shape != "cylinder":
        return _designated_point(rng, shape, size, near_edge=False)
    if shape in ("L", "T"):
        extent = max(size[0], size[1])
        drawn = rng.uniform(-extent, extent, (200, 2))
        point = max(drawn, key=lambda p: edge_distance(shape, size, p))
        return [round(float(v), 4) for v in point]
    reach = 0.002 if shape == "cylinder" else 0.008
    while True:
        point = rng.uniform(-reach, reach, 2)
        if np.linalg.norm(point) <= reach and edge_distance(shape, size, point) >= min(0.004, size[0] / 2):
            return [round(float(v), 4) for v in point]


def _turn_start(rng: np.random.Generator, shape: str, size: list[float]
                ) -> tuple[float, np.ndarray, np.ndarray, float] | None:
    """The turning suites' start: the target's yaw and position anywhere, the pusher
    ``TURN_GAP`` beyond its footprint circle on any side: (yaw, position, pusher, footprint
    radius), or None where the pusher would start out of its range or against the object."""
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_LIMIT, PUSHER_RADIUS

    half = lib.footprint_half_extents(shape, np.asarray(size))
    radius = lib.footprint_radius(shape, np.asarray(size))
    yaw = float(rng.uniform(-math.pi, math.pi))
    pos = rng.uniform(-0.06, 0.06, 2)
    angle = float(rng.uniform(-math.pi, math.pi))  # where the pusher starts, seen from the object
    pusher = pos + (radius + rng.uniform(*TURN_GAP)) * np.array([math.cos(angle), math.sin(angle)])
    if np.any(np.abs(pusher) > PUSHER_LIMIT) or _footprint_gap(pusher, pos, yaw, half) < PUSHER_RADIUS + 0.006:
        return None
    return yaw, pos, pusher, radius


def _turn_goal(env: Any, rng: np.random.Generator, local: list[float], pos: np.ndarray,
               pusher: np.ndarray) -> np.ndarray | None:
    """The turning suites' goal: 4-8 px along the push from the designated point (object 0's
    ``local``, ``env`` reset to the scene), or None where the point or its goal lies within
    2 px of the image's border."""
    point = env.body_point(0, local)
    start = env.project(point[None])[0]
    direction = (pos - pusher) / np.linalg.norm(pos - pusher)
    _, offset = _pixel_offset_along(env, point, direction, float(rng.uniform(4.0, 8.0)))
    if np.any(start < 2) or np.any(start > IMAGE_SIZE - 3) \
            or np.any(start + offset < 2) or np.any(start + offset > IMAGE_SIZE - 3):
        return None
    return offset


def _turn_task(env: Any, rng: np.random.Generator, index: int) -> dict[str, Any]:
    """Task ``index`` of ``track_turn`` or ``track_turn_tune`` (see the module docstring)."""
    from vfmpc.sim import objects as lib

    shape = TURN_SHAPES[index % len(TURN_SHAPES)]
    colour_class = TURN_COLOURS[(index // 2) % len(TURN_COLOURS)]
    point_kind = "centre" if shape == "cylinder" else TURN_POINTS[index % len(TURN_POINTS)]
    while True:
        size = _size(rng, shape, elongated=False)
        rgb = _colour(rng, colour_class)
        placed = _turn_start(rng, shape, size)
        if placed is None:
            continue
        yaw, pos, pusher, radius = placed
        target = lib.SampledObject(shape, np.asarray(size), np.append(rgb, 1.0), float(rng.uniform(0.05, 0.3)),
                                   float(rng.uniform(0.4, 1.0)))
        objects = [_object_dict(target, pos, yaw)]
        if index % 2 == 1:
            direction = (pos - pusher) / np.linalg.norm(pos - pusher)
            objects += _distractors(rng, rgb, pos, radius, direction, pusher)
        scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
        if not _placed_unoccluded(env, scene, index):
            continue
        designated = [{"object": 0, "local": _turn_point(rng, shape, size, point_kind)}]
        if any(hidden(env, designated)):
            continue
        offset = _turn_goal(env, rng, designated[0]["local"], pos, pusher)
        if offset is None:
            continue
        task = {"name": f"turn{index:02d}_{shape}_{point_kind}", "seed": index, "robot": index % 10, "steps": STEPS,
                "pusher": scene["pusher"], "objects": objects, "designated": designated,
                "goals": [{"offset_px": [round(float(v), 3) for v in offset]}]}
        checks = [straight_turns(env, task, seed) for seed in TURN_CHECK_SEEDS]
        if all(c.turned > TURN_MIN and c.inside for c in checks):
            return task


def _fastturn_point(rng: np.random.Generator, shape: str, size: list[float], kind: str) -> list[float]:
    """An L's or T's top-face point FASTTURN_EDGE inside its outline; for ``arm_end`` also within
    FASTTURN_ARM_END of the far end of one of its bars (drawn at random)."""
    rects = top_rectangles(shape, size)
    extent = max(max(abs(cx) + hx, abs(cy) + hy) for cx, cy, hx, hy in rects)
    ends = []  # both ends of each bar along its length
    for cx, cy, hx, hy in rects:
        along = np.array([1.0, 0.0]) if hx >= hy else np.array([0.0, 1.0])
        half = max(hx, hy)
        ends += [np.array([cx, cy]) + sign * half * along for sign in (-1.0, 1.0)]
    while True:
        point = rng.uniform(-extent, extent, 2)
        if not FASTTURN_EDGE[0] <= edge_distance(shape, size, point) <= FASTTURN_EDGE[1]:
            continue
        if kind == "arm_end" and min(np.linalg.norm(point - e) for e in ends) > FASTTURN_ARM_END:
            continue
        return [round(float(v), 4) for v in point]


def _fastturn_task(env: Any, rng: np.random.Generator, index: int) -> dict[str, Any]:
    """Task ``index`` of ``track_fastturn`` or ``track_fastturn_tune`` (see the module docstring)."""
    from vfmpc.sim import objects as lib

    shape = FASTTURN_SHAPES[index % len(FASTTURN_SHAPES)]
    colour_class = FASTTURN_COLOURS[(index // 2) % len(FASTTURN_COLOURS)]
    point_kind = FASTTURN_POINTS[(index // 2) % len(FASTTURN_POINTS)]
    while True:
        t = rng.uniform(0.008, 0.014)
        size = [rng.uniform(0.022, 0.045), rng.uniform(0.022, 0.045), t, rng.uniform(0.01, 0.02)]
        rgb = _colour(rng, colour_class)
        placed = _turn_start(rng, shape, size)
        if placed is None:
            continue
        yaw, pos, pusher, _ = placed
        target = lib.SampledObject(shape, np.asarray(size), np.append(rgb, 1.0), float(rng.uniform(0.05, 0.2)),
                                   float(rng.uniform(0.3, 0.8)))
        objects = [_object_dict(target, pos, yaw)]
        scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
        if not _placed_unoccluded(env, scene, index):
            continue
        designated = [{"object": 0, "local": _fastturn_point(rng, shape, size, point_kind)}]
        if any(hidden(env, designated)):
            continue
        offset = _turn_goal(env, rng, designated[0]["local"], pos, pusher)
        if offset is None:
            continue
        task = {"name": f"fast{index:02d}_{shape}_{point_kind}", "seed": index, "robot": index % 10,
                "steps": STEPS, "pusher": scene["pusher"], "objects": objects, "designated": designated,
                "goals": [{"offset_px": [round(float(v), 3) for v in offset]}]}
        checks = [straight_turns(env, task, seed) for seed in TURN_CHECK_SEEDS]
        if all(c.turned > FASTTURN_MIN and c.inside and c.largest_step > FASTTURN_STEP for c in checks):
            return task


def outline_gap(shape: str, size: list[float], point: np.ndarray) -> float:
    """Distance (metres) from an object-frame point to the top face's outline (0 inside)."""
    rects = top_rectangles(shape, size)
    point = np.asarray(point, np.float64)
    if shape == "cylinder":
        return max(float(np.linalg.norm(point)) - rects[0][2], 0.0)
    return min(float(np.linalg.norm(np.maximum(np.abs(point - [cx, cy]) - [hx, hy], 0.0)))
               for cx, cy, hx, hy in rects)


def _resting_pusher(rng: np.random.Generator, shape: str, size: list[float], pos: np.ndarray,
                    yaw: float) -> np.ndarray:
    """A pusher position ``REST_GAP`` from the target's outline: on a ray in a random direction
    from the centre of one of its parts (an L's frame origin lies off the L), where the rod's
    surface first lies that far from every part."""
    from vfmpc.sim.scene import PUSHER_RADIUS

    rects = top_rectangles(shape, size)
    cx, cy, _, _ = rects[int(rng.integers(len(rects)))]
    gap = PUSHER_RADIUS + float(rng.uniform(*REST_GAP))
    angle = float(rng.uniform(-math.pi, math.pi))
    origin, ray = np.array([cx, cy]), np.array([math.cos(angle), math.sin(angle)])
    lo, hi = 0.0, 0.0
    while outline_gap(shape, size, origin + hi * ray) < gap:
        lo, hi = hi, hi + 0.002
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if outline_gap(shape, size, origin + mid * ray) < gap else (lo, mid)
    c, s = math.cos(yaw), math.sin(yaw)
    return pos + np.array([[c, -s], [s, c]]) @ (origin + hi * ray)


def _rest_task(env: Any, rng: np.random.Generator, index: int) -> dict[str, Any]:
    """Task ``index`` of ``track_rest`` or ``track_rest_tune`` (see the module docstring)."""
    from vfmpc.sim import objects as lib
    from vfmpc.sim.scene import PUSHER_LIMIT

    shape = TRACK_SHAPES[index % len(TRACK_SHAPES)]
    colour_class = REST_COLOURS[(index // len(TRACK_SHAPES)) % len(REST_COLOURS)]
    points = 2 if index % 3 == 2 else 1
    while True:
        size = _size(rng, shape, elongated=False)
        rgb = _colour(rng, colour_class)
        yaw = float(rng.uniform(-math.pi, math.pi))
        pos = rng.uniform(-0.07, 0.07, 2)
        pusher = _resting_pusher(rng, shape, size, pos, yaw)
        if np.any(np.abs(pusher) > PUSHER_LIMIT):
            continue
        target = lib.SampledObject(shape, np.asarray(size), np.append(rgb, 1.0), float(rng.uniform(0.05, 0.3)),
                                   float(rng.uniform(0.4, 1.0)))
        objects = [_object_dict(target, pos, yaw)]
        scene = {"robot": index % 10, "pusher": [round(float(v), 4) for v in pusher], "objects": objects}
        try:
            env.reset(seed=index, options={"scene": scene})
        except ValueError:  # the object outside the bin
            continue
        locals_ = [_designated_point(rng, shape, size, near_edge=rng.random() < 0.5) for _ in range(points)]
        if points == 2 and np.linalg.norm(np.subtract(*locals_)) < REST_POINTS_APART:
            continue
        designated = [{"object": 0, "local": p} for p in locals_]
        # The rod rests beside the face, not over a point: its 7x7 render pixels all show the object.
        if any(not _visible(env, 0, env.project(env.body_point(0, p["local"])[None])[0]) for p in designated):
            continue
        offset = _turn_goal(env, rng, designated[0]["local"], pos, pusher)
        if offset is None:
            continue
        starts = [env.project(env.body_point(0, p["local"])[None])[0] for p in designated]
        if any(np.any(s + offset < 2) or np.any(s + offset > IMAGE_SIZE - 3) for s in starts):
            continue
        name = f"rest{index:02d}_{shape}" + ("_two" if points == 2 else "")
        return {"name": name, "seed": index, "robot": index % 10, "steps": STEPS, "pusher": scene["pusher"],
                "objects": objects, "designated": designated,
                "goals": [{"offset_px": [round(float(v), 3) for v in offset]} for _ in designated]}


DESCRIPTIONS = {
    "default": "10 pushes of novel objects, designated pixel 4-6 px from its goal at 64x64, "
    "pusher 5-8 cm behind the object w.r.t. the goal direction (within 40 deg); "
    "generated by python -m vfmpc.eval.make_suites",
    "tune": "10 pushes drawn like 'default' from another seed, for choosing controller "
    "settings (report on 'default'); generated by python -m vfmpc.eval.make_suites",
    "rotate": "10 two-pixel tasks turning an elongated novel object 35-55 deg about its centre; "
    "generated by python -m vfmpc.eval.make_suites",
    "mixed": "10 pushes drawn like 'default' of train- or novel-family objects (no capsules), mass "
    "0.05-0.4 kg, friction 0.3-1.0, with 1-2 distractors of the same kinds; "
    "generated by python -m vfmpc.eval.make_suites",
    "mixed_tune": "10 pushes drawn like 'mixed' from another seed, for choosing checkpoints and "
    "settings (report on 'mixed'); generated by python -m vfmpc.eval.make_suites",
    "track": "24 tracking tasks (vfmpc track-eval): box, cylinder, L, T; bright, dark, grey and "
    "low-contrast colours; same-coloured distractors beside the push; points near edges; the pusher "
    "hiding the point (hide, sweep); two-point turns (rotate); generated by python -m vfmpc.eval.make_suites",
    "track_tune": "24 tracking tasks drawn like 'track' from another seed, for choosing tracker "
    "settings (report on 'track'); generated by python -m vfmpc.eval.make_suites",
    "track_arrive_tune": "24 tracking tasks for choosing tracker settings against the pusher rod arriving "
    "over the point (report on 'track'): hide and sweep pushes in directions spread wider than 'track', "
    "goals 4-8 px away, every shape, colour class and camera; generated by python -m vfmpc.eval.make_suites",
    "track_early_tune": "24 tracking tasks for choosing tracker settings against the pusher rod arriving "
    "over the point early (report on 'track'): hide and sweep pushes starting near the object, the rod over "
    "the point within the servo's first 3 steps; every shape, camera and colour class, pale ones twice as "
    "often; generated by python -m vfmpc.eval.make_suites",
    "track_turn": "24 tracking tasks of long one-way pushes that turn the object more than a radian "
    "(vfmpc track-eval --pushes straight): boxes of many aspects, L, T, cylinders; every colour class and "
    "camera; points near the centre, off it and near an edge; single objects and clutter; "
    "generated by python -m vfmpc.eval.make_suites",
    "track_turn_tune": "24 tracking tasks drawn like 'track_turn' from another seed, for choosing tracker "
    "settings (report on 'track_turn'); generated by python -m vfmpc.eval.make_suites",
    "track_hide_tune": "16 tracking tasks for choosing tracker settings against the pusher rod hiding the point "
    "as it pushes away from the camera (report on 'track_hide'): three in four a long dark navy box "
    "(aspect 2.2-3.5), the fourth a grey L beside a grey L; a ground-truth servo push hides the point for "
    "1-3 steps and shows it again; generated by python -m vfmpc.eval.make_suites",
    "track_hide": "16 tracking tasks drawn like 'track_hide_tune' from another seed (held out: report once); "
    "generated by python -m vfmpc.eval.make_suites",
    "track_fastturn_tune": "24 tracking tasks for choosing tracker settings against fast turns of L and T "
    "shapes under one-way pushes (report on 'track_fastturn'): small L and T of every colour class, every camera, "
    "points 2-5 mm inside an edge or near an arm's end, never hidden at the start; two straight check pushes "
    "turn each more than 1.2 rad, 0.15 rad in one step at least; generated by python -m vfmpc.eval.make_suites",
    "track_fastturn": "24 tracking tasks drawn like 'track_fastturn_tune' from another seed (choose on the tune "
    "suite); generated by python -m vfmpc.eval.make_suites",
    "track_rest_tune": "16 tracking tasks for choosing tracker settings against the pusher rod resting against "
    "a dull face (report on 'track_rest'): a grey or dull box, cylinder, L or T, the rod 0.5-2 mm from its "
    "outline, one task in three with two points, every camera; --pushes still is the static-jitter test; "
    "generated by python -m vfmpc.eval.make_suites",
    "track_rest": "16 tracking tasks drawn like 'track_rest_tune' from another seed (held out: report once); "
    "generated by python -m vfmpc.eval.make_suites",
    "track_occlude_tune": "24 tracking tasks for choosing tracker settings against the pusher rod "
    "(report on 'track'): hide and sweep pushes of pale targets (the near-white rod's colours) with "
    "a same-coloured distractor beside; generated by python -m vfmpc.eval.make_suites",
}


def make_suite(name: str, count: int | None = None) -> dict[str, Any]:
    from vfmpc.sim import PushEnv

    rng = np.random.default_rng(SUITE_SEEDS[name])
    env = PushEnv(image_size=IMAGE_SIZE)
    if count is None:
        count = OCCLUDE_TASKS if name == "track_occlude_tune" else HIDE_TASKS if name in HIDE_SUITES \
            else REST_TASKS if name in REST_SUITES else TRACK_TASKS if name in TRACK_SUITES else 10
    try:
        if name in PUSH_SUITES:
            tasks = [_push_task(env, rng, i, mixed=name in MIXED_SUITES) for i in range(count)]
        elif name in TURN_SUITES:
            tasks = [_turn_task(env, rng, i) for i in range(count)]
        elif name in FASTTURN_SUITES:
            tasks = [_fastturn_task(env, rng, i) for i in range(count)]
        elif name in REST_SUITES:
            tasks = [_rest_task(env, rng, i) for i in range(count)]
        elif name in TRACK_SUITES:
            tasks = [_track_task(env, rng, i, _track_plan(name, i)) for i in range(count)]
        else:
            tasks = [_rotate_task(env, rng, i) for i in range(count)]
    finally:
        env.close()
    suite = {"image_size": IMAGE_SIZE, "description": DESCRIPTIONS[name], "tasks": tasks}
    parse_tasks(suite, f"{name}.json")  # what we write must load
    return suite


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(TASKS_DIR), help="folder for the suites' JSON files")
    parser.add_argument("--suites", default=",".join(SUITE_SEEDS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.suites.split(","):
        suite = make_suite(name)
        path = out / f"{name}.json"
        write_json_atomic(path, suite, indent=1)
        print(f"{path}: {len(suite['tasks'])} tasks")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
