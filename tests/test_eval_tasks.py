"""Task files: clear errors naming the field, and the built-in suites as specified."""
from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from vfmpc.eval.tasks import TASKS_DIR, load_tasks, parse_tasks

TASK = {
    "name": "t0",
    "seed": 7,
    "robot": 3,
    "steps": 15,
    "pusher": [0.05, -0.12],
    "objects": [
        {"shape": "box", "size": [0.03, 0.02, 0.02], "pos": [0.0, 0.0], "yaw": 0.4,
         "rgba": [0.8, 0.2, 0.2, 1], "mass": 0.1, "friction": 0.6}
    ],
    "designated": [{"object": 0, "local": [0.0, 0.0]}],
    "goals": [{"offset_px": [0.0, 5.0]}],
}


def suite_with(**changes) -> dict:
    task = copy.deepcopy(TASK)
    for key, value in changes.items():
        if value is None:
            del task[key]
        else:
            task[key] = value
    return {"image_size": 64, "tasks": [task]}


def test_the_documented_example_parses():
    suite = parse_tasks(suite_with(), "example.json")
    task = suite.tasks[0]
    assert suite.image_size == 64 and task.name == "t0" and task.steps == 15
    assert task.designated[0].object == 0 and task.goals[0].kind == "offset_px"
    assert task.scene()["objects"][0]["shape"] == "box"
    # Round trip through the writer.
    assert parse_tasks(json.loads(json.dumps(suite.to_dict())), "again.json").tasks[0] == task


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"objects": [dict(TASK["objects"][0], shape="sphere")]}, r"tasks\[0\]\.objects\[0\]\.shape: unknown shape 'sphere'"),
        ({"objects": [dict(TASK["objects"][0], size=[0.03, 0.02])]}, r"tasks\[0\]\.objects\[0\]\.size: a box needs 3 numbers"),
        ({"steps": None}, r"tasks\[0\]\.steps: missing required field"),
        ({"goals": None}, r"tasks\[0\]\.goals: missing required field"),
        ({"designated": [{"object": 2, "local": [0, 0]}]}, r"tasks\[0\]\.designated\[0\]\.object: index 2 out of range \(the task has 1 object\)"),
        ({"designated": [{"object": 0}]}, r"tasks\[0\]\.designated\[0\]\.local: missing required field"),
        ({"goals": [{"teleport": [1, 2]}]}, r"tasks\[0\]\.goals\[0\]\.teleport: unknown goal type"),
        ({"goals": [{"pixel": [1, 2], "offset_px": [0, 1]}]}, r"tasks\[0\]\.goals\[0\]: expected exactly one of"),
        ({"goals": [{"pixel": [70, 2]}]}, r"tasks\[0\]\.goals\[0\]\.pixel: .* outside the 64x64 image"),
        ({"goals": [{"world": [0.1]}]}, r"tasks\[0\]\.goals\[0\]\.world: expected a list of 2 or 3 numbers"),
        ({"goals": []}, r"tasks\[0\]\.goals: expected a list of 1 goals"),
        ({"pusher": [0.05]}, r"tasks\[0\]\.pusher: expected a list of 2 numbers"),
        ({"pusher": [0.5, 0.0]}, r"tasks\[0\]\.pusher: .* outside the pusher range"),
        ({"steps": 0}, r"tasks\[0\]\.steps: expected an integer >= 1"),
        ({"robot": "three"}, r"tasks\[0\]\.robot: expected an integer"),
        ({"colour": "red"}, r"tasks\[0\]\.colour: unknown field"),
    ],
)
def test_errors_name_the_file_and_the_field(changes, message):
    with pytest.raises(ValueError, match=r"^bad\.json: " + message):
        parse_tasks(suite_with(**changes), "bad.json")


def test_suite_level_errors():
    with pytest.raises(ValueError, match=r"^s\.json: tasks: missing required field"):
        parse_tasks({"image_size": 64}, "s.json")
    with pytest.raises(ValueError, match=r"tasks: expected a non-empty list"):
        parse_tasks({"tasks": []}, "s.json")
    with pytest.raises(ValueError, match=r"image_size: expected an integer"):
        parse_tasks({"image_size": "64", "tasks": [TASK]}, "s.json")
    with pytest.raises(ValueError, match=r"tasks\[1\]\.name: duplicate name 't0'"):
        parse_tasks({"tasks": [TASK, TASK]}, "s.json")
    with pytest.raises(ValueError, match=r"expected a JSON object"):
        parse_tasks([TASK], "s.json")


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"steps": 1001}, r"tasks\[0\]\.steps: expected an integer <= 1000, got 1001"),
        ({"steps": 10**7}, r"tasks\[0\]\.steps: expected an integer <= 1000"),
        ({"designated": [{"object": 0, "local": [0, 0]}] * 17, "goals": [{"offset_px": [0, 1]}] * 17},
         r"tasks\[0\]\.designated: at most 16 points per task, got 17"),
    ],
)
def test_task_limits(tmp_path, changes, message):
    path = tmp_path / "big.json"
    path.write_text(json.dumps(suite_with(**changes)))
    with pytest.raises(ValueError, match=r"^big\.json: " + message):
        load_tasks(path)
    path.write_text(json.dumps(suite_with(steps=1000)))
    assert load_tasks(path).tasks[0].steps == 1000  # the limit itself is allowed


def test_suite_limits_are_checked_before_any_task_is_parsed():
    many = {"tasks": [dict(TASK, name=f"t{i}") for i in range(1001)]}
    with pytest.raises(ValueError, match=r"^s\.json: tasks: at most 1000 tasks per file, got 1001$"):
        parse_tasks(many, "s.json")
    with pytest.raises(ValueError, match=r"^s\.json: image_size: expected an integer <= 1024, got 4096$"):
        parse_tasks({"image_size": 4096, "tasks": [TASK]}, "s.json")
    deep: object = 1.0
    for _ in range(40):
        deep = [deep]
    with pytest.raises(ValueError, match=r"^s\.json: nested more than 32 levels deep"):
        parse_tasks({"tasks": [dict(TASK, pusher=deep)]}, "s.json")


def test_oversized_and_deeply_nested_files_are_one_line_errors(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 200_000 + "]" * 200_000)  # beyond the JSON decoder's recursion limit
    with pytest.raises(ValueError, match=r"deep\.json: nested too deeply to be a task file") as info:
        load_tasks(deep)
    assert "\n" not in str(info.value)
    huge = tmp_path / "huge.json"
    huge.write_text(json.dumps(suite_with()) + " " * (16 << 20))
    with pytest.raises(ValueError, match=r"^huge\.json: \d+ bytes, more than a task file may hold"):
        load_tasks(huge)


def test_eval_cli_reports_a_task_file_beyond_the_limits_in_one_line(tmp_path, capsys):
    from vfmpc.cli import main as cli_main

    path = tmp_path / "long.json"
    path.write_text(json.dumps(suite_with(steps=10**7)))
    assert cli_main(["eval", "--tasks", str(path), "--methods", "random"]) == 2
    err = capsys.readouterr().err
    assert err == "vfmpc eval: error: long.json: tasks[0].steps: expected an integer <= 1000, got 10000000\n"
    assert cli_main(["eval", "--tasks", "default", "--methods", "random", "--steps", "1001"]) == 2
    assert capsys.readouterr().err == "vfmpc eval: error: steps: at most 1000 (as in a task file), got 1001\n"


def test_load_tasks_reports_missing_files_and_bad_json(tmp_path):
    with pytest.raises(ValueError, match="neither a built-in suite"):
        load_tasks(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match=r"broken\.json: not valid JSON"):
        load_tasks(broken)
    good = tmp_path / "mine.json"
    good.write_text(json.dumps(suite_with()))
    assert load_tasks(good).name == "mine"


@pytest.mark.parametrize("name", ["default", "tune", "mixed", "mixed_tune"])
def test_push_suites_match_their_specification(env, name):
    """10 pushes, 4-6 px from the goal, the pusher 5-8 cm behind the object w.r.t. the goal
    direction (within 40 degrees); "tune" is built like "default" (novel objects), "mixed" and
    "mixed_tune" of train- and novel-family objects with 1-2 distractors."""
    from vfmpc.eval.make_suites import MIXED_FRICTION, MIXED_MASS
    from vfmpc.sim import classify_object

    suite = load_tasks(name)
    assert suite.name == name and len(suite.tasks) == 10 and suite.image_size == 64
    assert len({t.robot for t in suite.tasks}) == 10
    mixed = name.startswith("mixed")
    families = []
    for task in suite.tasks:
        for obj in task.objects:
            family = classify_object(obj["shape"], np.asarray(obj["size"]), np.asarray(obj["rgba"]))
            assert family == "novel" or (mixed and family == "train"), (task.name, obj)
            assert obj["shape"] != "capsule"
            if mixed:
                assert MIXED_MASS[0] <= obj["mass"] <= MIXED_MASS[1]
                assert MIXED_FRICTION[0] <= obj["friction"] <= MIXED_FRICTION[1]
        families.append(classify_object(task.objects[0]["shape"], np.asarray(task.objects[0]["size"]),
                                        np.asarray(task.objects[0]["rgba"])))
        if mixed:
            assert 2 <= len(task.objects) <= 3, task.name
        env.reset(seed=task.seed, options={"scene": task.scene()})
        start, goals = task.resolve(env, 64)
        distance = float(np.linalg.norm(goals - start))
        assert 4.0 - 1e-6 <= distance <= 6.0 + 1e-6, (task.name, distance)
        # Goal direction on the table: where the designated point would have to go.
        point = env.body_point(0, [0.0, 0.0])
        goal_xy = env.pixel_to_table(goals, height=point[2])[0]
        direction = goal_xy - point[:2]
        behind = np.asarray(task.objects[0]["pos"]) - np.asarray(task.pusher)
        assert 0.05 - 1e-3 <= np.linalg.norm(behind) <= 0.08 + 1e-3, task.name
        cos = behind @ direction / np.linalg.norm(behind) / np.linalg.norm(direction)
        assert math.degrees(math.acos(np.clip(cos, -1, 1))) <= 40.5, task.name
    if mixed:  # targets of both families, and objects' masses over most of the range
        assert set(families) == {"train", "novel"}
        masses = [o["mass"] for t in suite.tasks for o in t.objects]
        assert max(masses) - min(masses) > 0.5 * (MIXED_MASS[1] - MIXED_MASS[0])


@pytest.mark.parametrize("test,tune", [("default", "tune"), ("mixed", "mixed_tune")])
def test_tune_suite_is_disjoint_from_the_test_suite(test, tune):
    default, tune = load_tasks(test), load_tasks(tune)
    scenes = {json.dumps(t.objects, sort_keys=True) for t in default.tasks}
    assert not scenes & {json.dumps(t.objects, sort_keys=True) for t in tune.tasks}


def test_rotate_suite_asks_for_rotations(env):
    suite = load_tasks("rotate")
    assert len(suite.tasks) == 10
    for task in suite.tasks:
        assert len(task.designated) == 2 and all(g.kind == "world" for g in task.goals)
        env.reset(seed=task.seed, options={"scene": task.scene()})
        start, goals = task.resolve(env, 64)
        a, b = start[1] - start[0], goals[1] - goals[0]
        turn = math.degrees(math.atan2(a[1] * b[0] - a[0] * b[1], a @ b))
        assert 15.0 <= abs(turn) <= 80.0, (task.name, turn)  # 35-55 deg on the table, seen obliquely
        assert task.name.endswith("ccw") or task.name.endswith("cw")


def test_builtin_suites_are_what_the_generator_writes(tmp_path):
    from vfmpc.eval.make_suites import main
    from vfmpc.eval.tasks import TASKS_DIR

    assert main(["--out", str(tmp_path), "--suites", "default,rotate,tune,mixed,mixed_tune"]) == 0
    for name in ("default", "rotate", "tune", "mixed", "mixed_tune"):
        assert (tmp_path / f"{name}.json").read_text() == (TASKS_DIR / f"{name}.json").read_text()


@pytest.mark.parametrize("name", ["track", "track_tune", "track_occlude_tune", "track_arrive_tune", "track_early_tune",
                                  "track_turn_tune", "track_turn", "track_hide_tune", "track_hide",
                                  "track_fastturn_tune", "track_fastturn", "track_rest_tune", "track_rest"])
def test_tracking_suites_start_as_the_generator_draws_them(name):
    """The first tasks (push, hide, sweep: a ground-truth servo push checks that the rod hides
    the point) drawn again equal the committed ones. Not the whole suites: a marginal simulated
    check can fall the other way on another CPU and change every later draw
    (docs/EVALUATION.md, under the command list)."""
    from vfmpc.eval.make_suites import make_suite

    drawn = make_suite(name, count=3)["tasks"]
    committed = json.loads((TASKS_DIR / f"{name}.json").read_text())["tasks"][:3]
    assert json.loads(json.dumps(drawn)) == committed


def test_the_occluding_suite_holds_pale_targets_beside_their_twins_under_the_rod():
    """``track_occlude_tune``: hide and sweep pushes only, every target pale (most within a
    few per cent of the rod's colour), each with a same-coloured distractor, every shape."""
    from vfmpc.eval.make_suites import ROD_RGB

    suite = load_tasks("track_occlude_tune")
    assert len(suite.tasks) == 24
    assert {t.name.split("_")[1] for t in suite.tasks} == {"hide", "sweep"}
    assert {t.objects[0]["shape"] for t in suite.tasks} == {"box", "cylinder", "L", "T"}
    for task in suite.tasks:
        rgb = np.asarray(task.objects[0]["rgba"][:3])
        assert rgb.min() >= 0.55, task.name
        assert any(o["rgba"] == task.objects[0]["rgba"] for o in task.objects[1:]), task.name
    near = [np.abs(np.asarray(t.objects[0]["rgba"][:3]) - ROD_RGB).max() <= 0.07 for t in suite.tasks]
    assert sum(near) >= 12


def _check_rod_suite(name: str, rod_coloured: int):
    """A hide-and-sweep tracking suite: 24 tasks, every shape and camera, at least three bright,
    three dark, three low-contrast targets and ``rod_coloured`` of the rod's own colour, no
    scene of ``track``; returns it."""
    import colorsys

    from vfmpc.eval.make_suites import ROD_RGB, TABLE_RGB, WALL_RGB

    suite = load_tasks(name)
    assert len(suite.tasks) == 24 and suite.image_size == 64
    assert {t.name.split("_")[1] for t in suite.tasks} == {"hide", "sweep"}
    assert {t.objects[0]["shape"] for t in suite.tasks} == {"box", "cylinder", "L", "T"}
    assert {t.robot for t in suite.tasks} == set(range(10))
    rgb = [np.asarray(t.objects[0]["rgba"][:3]) for t in suite.tasks]
    hsv = [colorsys.rgb_to_hsv(*c) for c in rgb]
    assert sum(v >= 0.8 and s >= 0.55 for _, s, v in hsv) >= 3  # bright
    assert sum(v <= 0.3 for _, _, v in hsv) >= 3  # dark
    assert sum(min(np.abs(c - b).max() for b in (TABLE_RGB, WALL_RGB)) <= 0.1 for c in rgb) >= 3  # low contrast
    assert sum(np.abs(c - ROD_RGB).max() <= 0.07 for c in rgb) >= rod_coloured  # the rod's own colour
    track = {json.dumps(t.objects, sort_keys=True) for t in load_tasks("track").tasks}
    assert not any(json.dumps(t.objects, sort_keys=True) in track for t in suite.tasks)
    return suite


def test_the_track_arrive_suite_brings_the_rod_over_every_kind_of_face():
    """``track_arrive_tune``: hide and sweep pushes only, every shape, every camera, every
    colour class (bright, dark, grey, near the table's or the walls' colour, pale), push
    directions spread wider than ``track``'s, goals up to 8 px away; no scene of ``track``."""
    suite = _check_rod_suite("track_arrive_tune", rod_coloured=2)
    distances = [float(np.hypot(*t.goals[0].value)) for t in suite.tasks if t.goals[0].kind == "offset_px"]
    assert len(distances) == 24
    assert max(distances) > 6.0 and min(distances) >= 4.0 - 1e-6 and max(distances) <= 8.0 + 1e-6


def test_the_track_early_suite_brings_the_rod_over_the_point_in_the_first_steps(env):
    """``track_early_tune``: hide and sweep pushes only, every shape, every camera, bright,
    dark, low-contrast and pale targets (some of the rod's own colour), most points near an
    edge; a ground-truth servo push hides the point within its first three steps; no scene of
    ``track``."""
    from vfmpc.eval.make_suites import EARLY_STEPS, _servo_hides, edge_distance

    suite = _check_rod_suite("track_early_tune", rod_coloured=4)
    edges = [edge_distance(t.objects[0]["shape"], t.objects[0]["size"], t.designated[0].local) for t in suite.tasks]
    assert sum(d <= 0.006 for d in edges) >= 12
    for task in suite.tasks[:4]:  # (the first four: a servo push each)
        count, _, first = _servo_hides(env, task.to_dict())
        assert count >= 1 and first <= EARLY_STEPS, (task.name, first)


def test_the_hide_suites_push_long_navy_boxes_and_grey_Ls_away_from_the_camera_behind_the_rod(env):
    """``track_hide_tune`` and ``track_hide``: 16 hide pushes each; three in four a long
    (aspect > 2) dark navy box, the fourth a grey L beside a grey L; the rod stands in front
    of a part of the target at the start but not over the point, and a ground-truth servo push
    hides the point for 1-3 steps and shows it again; the suites share no scene."""
    import colorsys

    from vfmpc.eval.make_suites import HIDE_STEPS, _servo_hides, _unoccluded

    scenes = []
    for name in ("track_hide_tune", "track_hide"):
        suite = load_tasks(name)
        assert len(suite.tasks) == 16 and suite.image_size == 64
        for i, task in enumerate(suite.tasks):
            assert task.name.endswith("_hide"), task.name
            target = task.objects[0]
            h, s, v = colorsys.rgb_to_hsv(*target["rgba"][:3])
            if i % 4 == 3:
                assert target["shape"] == "L" and s <= 0.12, task.name
                assert any(o["shape"] == "L" and o["rgba"] == target["rgba"] for o in task.objects[1:]), task.name
            else:
                assert target["shape"] == "box" and 0.58 <= h <= 0.7 and v <= 0.35, task.name
                assert max(target["size"][:2]) >= 2.1 * min(target["size"][:2]), task.name
            scenes.append(json.dumps(task.objects, sort_keys=True))
        for task in suite.tasks[:2]:  # (a servo push each)
            env.reset(seed=task.seed, options={"scene": task.scene()})
            assert not _unoccluded(env, task.scene(), task.seed), task.name
            count, seen_again, _ = _servo_hides(env, task.to_dict())
            assert HIDE_STEPS[0] <= count <= HIDE_STEPS[1] and seen_again, (task.name, count)
    assert len(set(scenes)) == len(scenes)


def test_the_rest_suites_rest_the_rod_against_dull_faces_of_every_shape(env):
    """``track_rest_tune`` and ``track_rest``: 16 tasks each, every shape and camera, a grey or
    dull target (saturation at most 0.35) alone, the rod's surface 0.5-2 mm from its outline
    and over no point, two points in one task in three; the suites share no scene."""
    import colorsys

    from vfmpc.eval.make_suites import REST_GAP, hidden, outline_gap
    from vfmpc.sim.scene import PUSHER_RADIUS

    scenes = []
    for name in ("track_rest_tune", "track_rest"):
        suite = load_tasks(name)
        assert len(suite.tasks) == 16 and suite.image_size == 64
        assert {t.objects[0]["shape"] for t in suite.tasks} == {"box", "cylinder", "L", "T"}
        assert {t.robot for t in suite.tasks} == set(range(10))
        assert sum(len(t.designated) == 2 for t in suite.tasks) == 5
        for task in suite.tasks:
            target = task.objects[0]
            assert len(task.objects) == 1, task.name
            assert colorsys.rgb_to_hsv(*target["rgba"][:3])[1] <= 0.35, task.name
            yaw, offset = target["yaw"], np.subtract(task.pusher, target["pos"])
            local = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]) @ offset
            gap = outline_gap(target["shape"], target["size"], local) - PUSHER_RADIUS
            assert REST_GAP[0] - 1e-4 <= gap <= REST_GAP[1] + 1e-4, (task.name, gap)
            scenes.append(json.dumps(task.objects, sort_keys=True))
        for task in suite.tasks[:2]:
            env.reset(seed=task.seed, options={"scene": task.scene()})
            assert not any(hidden(env, [{"object": p.object, "local": list(p.local)} for p in task.designated]))
    assert len(set(scenes)) == len(scenes)


def test_the_turning_suites_hold_long_one_way_pushes_that_turn_every_kind_of_object(env):
    """``track_turn_tune`` and ``track_turn``: 24 tasks each, boxes of many aspects, L, T and
    cylinders, every colour class and camera, points near the centre, off it and near an
    edge, single objects and clutter; the check pushes (``StraightPush``) turn the target
    more than a radian; the two suites and ``track`` share no scene."""
    import colorsys

    from vfmpc.eval.make_suites import ROD_RGB, TABLE_RGB, TURN_CHECK_SEEDS, TURN_MIN, WALL_RGB, straight_turns

    scenes = []
    for name in ("track_turn_tune", "track_turn"):
        suite = load_tasks(name)
        assert len(suite.tasks) == 24 and suite.image_size == 64
        assert {t.objects[0]["shape"] for t in suite.tasks} == {"box", "cylinder", "L", "T"}
        assert {t.robot for t in suite.tasks} == set(range(10))
        assert {t.name.split("_", 2)[2] for t in suite.tasks} == {"centre", "off_centre", "edge"}
        assert {len(t.objects) == 1 for t in suite.tasks} == {True, False}
        aspects = [max(o["size"][:2]) / min(o["size"][:2]) for o in (t.objects[0] for t in suite.tasks)
                   if o["shape"] == "box"]
        assert min(aspects) < 1.5 and max(aspects) > 2.0
        rgb = [np.asarray(t.objects[0]["rgba"][:3]) for t in suite.tasks]
        hsv = [colorsys.rgb_to_hsv(*c) for c in rgb]
        assert sum(v >= 0.8 and s >= 0.55 for _, s, v in hsv) >= 3  # bright
        assert sum(v <= 0.3 for _, _, v in hsv) >= 3  # dark
        assert sum(min(np.abs(c - b).max() for b in (TABLE_RGB, WALL_RGB)) <= 0.1 for c in rgb) >= 3  # low contrast
        assert sum(np.abs(c - ROD_RGB).max() <= 0.07 or c.min() >= 0.6 for c in rgb) >= 3  # pale
        for task in suite.tasks[:2]:  # (the first two: two pushes each)
            for seed in TURN_CHECK_SEEDS:
                check = straight_turns(env, task.to_dict(), seed)
                assert check.turned > TURN_MIN and check.inside, (name, task.name, seed, check)
        scenes.append({json.dumps(t.objects, sort_keys=True) for t in suite.tasks})
    track = {json.dumps(t.objects, sort_keys=True) for t in load_tasks("track").tasks}
    assert not scenes[0] & scenes[1] and not (scenes[0] | scenes[1]) & track


def test_the_fast_turning_suites_hold_small_L_and_T_turned_fast_with_points_near_edges(env):
    """``track_fastturn_tune`` and ``track_fastturn``: 24 tasks each, one L or T alone, every
    colour class and camera, the point 2-5 mm inside an edge (near an arm's end in half of
    them); the check pushes turn the target more than 1.2 rad, one step by 0.15 rad at
    least; the two suites share no scene with each other or with ``track_turn``."""
    from vfmpc.eval.make_suites import (FASTTURN_ARM_END, FASTTURN_EDGE, FASTTURN_MIN, FASTTURN_STEP,
                                        TURN_CHECK_SEEDS, edge_distance, straight_turns, top_rectangles)

    scenes = []
    for name in ("track_fastturn_tune", "track_fastturn"):
        suite = load_tasks(name)
        assert len(suite.tasks) == 24 and suite.image_size == 64
        assert {t.objects[0]["shape"] for t in suite.tasks} == {"L", "T"}
        assert {len(t.objects) for t in suite.tasks} == {1}
        assert {t.robot for t in suite.tasks} == set(range(10))
        for t in suite.tasks:
            o, local = t.objects[0], np.asarray(t.designated[0].local)
            assert FASTTURN_EDGE[0] - 1e-4 <= edge_distance(o["shape"], o["size"], local) <= FASTTURN_EDGE[1] + 1e-4
            if t.name.endswith("arm_end"):
                ends = [np.array([cx, cy]) + sign * max(hx, hy) * (np.array([1.0, 0.0]) if hx >= hy else np.array([0.0, 1.0]))
                        for cx, cy, hx, hy in top_rectangles(o["shape"], o["size"]) for sign in (-1.0, 1.0)]
                assert min(np.linalg.norm(local - e) for e in ends) <= FASTTURN_ARM_END + 1e-4
        assert sum(t.name.endswith("arm_end") for t in suite.tasks) == 12
        for task in suite.tasks[:2]:  # (the first two: two pushes each)
            for seed in TURN_CHECK_SEEDS:
                check = straight_turns(env, task.to_dict(), seed)
                assert check.turned > FASTTURN_MIN and check.inside and check.largest_step > FASTTURN_STEP, (name, task.name)
        scenes.append({json.dumps(t.objects, sort_keys=True) for t in suite.tasks})
    turn = {json.dumps(t.objects, sort_keys=True) for n in ("track_turn_tune", "track_turn") for t in load_tasks(n).tasks}
    assert not scenes[0] & scenes[1] and not (scenes[0] | scenes[1]) & turn


def test_tracking_suites_cover_what_a_scene_holds(env):
    """Shapes, colour classes (bright, dark, grey, near the table's or the walls' colour),
    same-coloured distractors, points near an edge, the rod hiding the point, every camera,
    two-point turns — in both suites, which share no scene."""
    import colorsys

    from vfmpc.eval.make_suites import TABLE_RGB, WALL_RGB, edge_distance, hidden

    scenes = []
    for name in ("track", "track_tune"):
        suite = load_tasks(name)
        assert len(suite.tasks) == 24 and suite.image_size == 64
        assert {t.robot for t in suite.tasks} == set(range(10))
        targets = [t.objects[0] for t in suite.tasks]
        assert {o["shape"] for o in targets} == {"box", "cylinder", "L", "T"}
        hsv = [colorsys.rgb_to_hsv(*o["rgba"][:3]) for o in targets]
        assert sum(v >= 0.8 and s >= 0.55 for _, s, v in hsv) >= 4  # bright
        assert sum(v <= 0.3 for _, _, v in hsv) >= 4  # dark
        assert sum(s <= 0.12 for _, s, _ in hsv) >= 4  # grey
        near = [min(np.abs(np.asarray(o["rgba"][:3]) - b).max() for b in (TABLE_RGB, WALL_RGB)) for o in targets]
        assert sum(d <= 0.1 for d in near) >= 4  # within 0.1 of the table's or the walls' colour
        same = [t for t in suite.tasks if any(o["rgba"] == t.objects[0]["rgba"] for o in t.objects[1:])]
        assert len(same) >= 6
        edges = [edge_distance(t.objects[0]["shape"], t.objects[0]["size"], p.local) for t in suite.tasks
                 for p in t.designated]
        assert sum(d <= 0.006 for d in edges) >= 6 and min(edges) >= 0.003 - 1e-9
        kinds = [t.name.split("_")[1] for t in suite.tasks]
        assert kinds.count("hide") >= 4 and kinds.count("sweep") >= 3 and kinds.count("rotate") >= 4
        for task in suite.tasks:
            if "rotate" in task.name:
                assert len(task.designated) == 2 and all(g.kind == "world" for g in task.goals)
            env.reset(seed=task.seed, options={"scene": task.scene()})
            assert not any(hidden(env, [{"object": p.object, "local": list(p.local)} for p in task.designated]))
        scenes.append({json.dumps(t.objects, sort_keys=True) for t in suite.tasks})
    assert not scenes[0] & scenes[1]
