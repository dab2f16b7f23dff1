"""``vfmpc track-eval``: tracker specs, recordings replayed to every tracker, the JSON layout,
GIFs, resuming, and CLI errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vfmpc.cli import main
from vfmpc.eval import track_eval
from vfmpc.eval.tasks import TaskSuite, load_tasks
from vfmpc.eval.track_eval import parse_pushes, parse_trackers, summarize


def test_tracker_specs_parse_and_build():
    specs = parse_trackers("flow, flow_v1,flow[size=128;search=4.5]")
    assert [s.label for s in specs] == ["flow", "flow_v1", "flow[size=128;search=4.5]"]
    tracker = specs[2].build(64)
    assert tracker.size == 128 and tracker.search == 4.5


@pytest.mark.parametrize("text, message", [
    ("magic", "unknown tracker 'magic'"),
    ("oracle", "unknown tracker 'oracle'"),  # ground truth is what the trackers are measured against
    ("flow[bogus=1]", r"flow\[bogus=1\].*bogus"),
    ("flow[size=8]", r"flow\[size=8\]: size"),
    ("flow[size]", "key=value"),
    ("flow,flow", "duplicate"),
    ("", "no tracker"),
])
def test_bad_tracker_specs_name_the_problem(text, message):
    with pytest.raises(ValueError, match=message):
        parse_trackers(text)


def test_bad_push_methods():
    assert parse_pushes("servo,still") == ["servo", "still"]
    with pytest.raises(ValueError, match="unknown push method 'teleport'"):
        parse_pushes("servo,teleport")
    with pytest.raises(ValueError, match="duplicate"):
        parse_pushes("random,random")


def test_the_straight_push_holds_one_action_that_drives_into_the_object_and_turns_it(env):
    """``straight``: one constant action per episode, drawn from the episode's seed, aimed
    beside the target's centre; on ``track_turn_tune`` it turns the target."""
    from vfmpc.control import StraightPush

    task = load_tasks("track_turn_tune").tasks[0]
    actions = {}
    for seed in (3, 3, 4):
        obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
        start, goals = task.resolve(env, 64)
        push = StraightPush(0, seed=seed)
        push.reset(env, obs, start, goals)
        yaw = env.object_pose(0)[2]
        steps = [push.act(env, obs) for _ in range(3)]
        assert all(np.array_equal(a, steps[0]) for a in steps)
        for _ in range(task.steps):
            obs, *_ = env.step(push.act(env, obs))
        actions.setdefault(seed, []).append(steps[0])
        assert abs(np.angle(np.exp(1j * (env.object_pose(0)[2] - yaw)))) > 0.3, seed
    assert np.array_equal(*actions[3]) and not np.array_equal(actions[3][0], actions[4][0])
    assert 0.35 <= np.linalg.norm(actions[4][0]) <= 0.6
    with pytest.raises(ValueError, match="speed"):
        StraightPush(0, speed=(0.5, 2.0))
    with pytest.raises(ValueError, match="obj"):
        StraightPush(-1)
    assert parse_pushes("straight,servo") == ["straight", "servo"]


def _suite(names: list[str]) -> TaskSuite:
    full = load_tasks("track_tune")
    return TaskSuite("track_tune", full.image_size, tuple(t for t in full.tasks if t.name in names), full.description)


def test_every_tracker_sees_the_same_recording_and_resumes(tmp_path, monkeypatch):
    suite = _suite(["track00_push", "track05_rotate_ccw"])
    specs = parse_trackers("flow,flow_v1")
    partial = tmp_path / "out.partial.jsonl"
    seen = []
    results = track_eval.track_eval(suite, specs, ["still", "servo"], repeats=2, partial_path=partial,
                                    progress=False, on_recording=seen.append)
    # servo and still are deterministic: one recording each, whatever the repeats
    assert [(r.task, r.push, r.repeat) for r in seen] == [
        ("track00_push", "still", 0), ("track05_rotate_ccw", "still", 0),
        ("track00_push", "servo", 0), ("track05_rotate_ccw", "servo", 0)]
    assert all(r.frames[256].shape == (16, 256, 256, 3) and r.frames[64].shape == (16, 64, 64, 3) for r in seen)
    for label in ("flow", "flow_v1"):
        assert [(e["task"], e["push"]) for e in results[label]] == [(r.task, r.push) for r in seen]
    flow = {(e["task"], e["push"]): e for e in results["flow"]}
    assert max(flow[("track00_push", "still")]["errors"]) <= 0.1  # no drift on a static scene
    assert flow[("track05_rotate_ccw", "servo")]["moved_px"] > 2.0
    assert max(e["final"] for e in results["flow"]) < 0.5
    assert len(flow[("track05_rotate_ccw", "servo")]["estimates"][0]) == 2  # both points

    def no_more_pushes(*args, **kwargs):
        raise AssertionError("a finished episode was pushed again")

    monkeypatch.setattr(track_eval, "record_push", no_more_pushes)
    again = track_eval.track_eval(suite, specs, ["still", "servo"], repeats=2, partial_path=partial, progress=False)
    assert again == results


def test_summary_figures():
    records = [
        {"push": "servo", "errors": [0.1, 0.2, 4.0, 0.3], "final": 0.3, "hidden": [False, True, False, False],
         "moved_px": 3.0, "update_ms": [10.0] * 4, "update_cpu_ms": [5.0] * 4},
        {"push": "servo", "errors": [0.0, 0.1, 0.1, 0.5], "final": 0.5, "hidden": [False] * 4,
         "moved_px": 1.0, "update_ms": [20.0] * 4, "update_cpu_ms": [6.0] * 4},
    ]
    summary = summarize({"t": records}, ["servo"])["t"]["servo"]
    assert summary["final"]["mean"] == pytest.approx(0.4) and summary["final"]["max"] == 0.5
    assert summary["worst_step"] == 4.0 and summary["lost_steps"] == 1 and summary["steps"] == 8
    assert summary["hidden_steps"] == 1 and summary["hidden_error_max"] == 0.2
    assert summary["after_hidden_error_max"] == 4.0  # the three steps after the point is seen again
    assert summary["update_ms"]["mean"] == 15.0 and summary["update_cpu_ms"]["mean"] == 5.5


def test_a_point_hidden_to_the_end_has_no_after_figure_and_the_table_says_so():
    from vfmpc.eval.track_eval import format_table

    records = [{"push": "straight", "errors": [0.1, 0.2, 0.3], "final": 0.3, "hidden": [False, True, True],
                "moved_px": 2.0, "update_ms": [10.0] * 3, "update_cpu_ms": [5.0] * 3}]
    summary = summarize({"flow": records}, ["straight"])
    assert summary["flow"]["straight"]["hidden_steps"] == 2
    assert not np.isfinite(summary["flow"]["straight"]["after_hidden_error_max"])
    table = format_table(summary)
    assert "0.30 / - (2)" in table and "nan" not in table


def test_cli_writes_the_table_json_and_gifs(tmp_path, capsys):
    out, gifs = tmp_path / "track.json", tmp_path / "gifs"
    assert main(["track-eval", "--tasks", "track_tune", "--limit", "1", "--trackers", "flow,flow_v1",
                 "--pushes", "still,random", "--json", str(out), "--gif", str(gifs), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| flow " in printed and "| flow_v1 " in printed and "final mean" in printed
    data = json.loads(out.read_text())
    assert data["suite"] == "track_tune" and data["pushes"] == ["still", "random"] and data["lost_px"] == 3.0
    figures = data["trackers"]["flow"]
    assert set(figures) == {"still", "random", "all"}
    for key in ("final", "worst_step", "lost_steps", "steps", "hidden_steps", "update_ms", "update_cpu_ms"):
        assert key in figures["all"]
    assert set(figures["all"]["final"]) == {"mean", "median", "p95", "max", "n"}
    episode = data["episodes"]["flow"][0]
    assert len(episode["errors"]) == len(episode["hidden"]) == len(episode["update_ms"]) == 15
    assert sorted(p.name for p in (gifs / "still").iterdir()) == ["track00_push_r0.gif"]
    assert (gifs / "random" / "track00_push_r0.gif").stat().st_size > 0
    assert not out.with_suffix(".partial.jsonl").exists()


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "nowhere.json"], "tasks"),
    (["--trackers", "magic"], "unknown tracker"),
    (["--pushes", "teleport"], "unknown push method"),
    (["--repeats", "0"], "repeats"),
    (["--limit", "0"], "limit"),
])
def test_cli_errors_are_one_line_and_exit_2(argv, message, capsys):
    assert main(["track-eval", *argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vfmpc track-eval: error:") and message in err and "\n" not in err


def test_replay_serves_only_recorded_sizes():
    suite = _suite(["track00_push"])
    from vfmpc.sim import PushEnv

    env = PushEnv(image_size=64)
    try:
        recording = track_eval.record_push(env, suite, suite.tasks[0], "still", 0, [128], seed=0)
    finally:
        env.close()
    assert sorted(recording.frames) == [64, 128] and recording.truth.shape == (16, 1, 2)
    assert not recording.hidden.any()
    with pytest.raises(ValueError, match="size: 256 was not recorded"):
        track_eval.replay(parse_trackers("flow")[0].build(64), recording)
    record = track_eval.replay(parse_trackers("flow[size=128]")[0].build(64), recording)
    assert np.max(record["errors"]) <= 0.1


def test_a_wrong_estimate_left_as_the_push_stops_is_corrected_on_the_still_frames_after(env):
    """``track_hide_tune``'s ``track10_hide`` under the servo, tracked without the first-frame
    rod rules: the rod hides the point and the estimate is over 5 px off when the push stops;
    on the still frames after it, fits a pixel or more away bring it back (0.09 px at the end).
    The still-scene rule must not hold those (it held it at 3.16 px when every fit had to agree
    1e-3 better, however far it moved). With the first-frame rules the estimate is never far
    off here, so they are switched off to make the case."""
    from vfmpc.control import FlowTracker

    suite = load_tasks("track_hide_tune")
    task = next(t for t in suite.tasks if t.name == "track10_hide")
    recording = track_eval.record_push(env, suite, task, "servo", 0, [256], seed=0)
    record = track_eval.replay(FlowTracker(64, first_frame_rod=False), recording)
    assert max(record["errors"]) > 5.0, record["errors"]  # the case: far off as the push stops
    assert record["final"] < 0.5, record["errors"]
