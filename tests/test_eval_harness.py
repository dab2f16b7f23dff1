"""``vfmpc eval`` end to end: episodes, the report JSON, GIFs, resuming, method specs."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from vfmpc.control import CEMSchedule, VisualMPCOptions
from vfmpc.eval import harness
from vfmpc.eval.episode import EvalConfig, along_across
from vfmpc.eval.harness import evaluate
from vfmpc.eval.methods import MethodSpec, make_controller, parse_methods
from vfmpc.eval.tasks import TaskSuite, load_tasks

SMALL_MPC = "visual_mpc[first_samples=8;first_iterations=2;replan_samples=8;elites=4]"
SMALL_ORACLE = "oracle_mpc[first_samples=8;first_iterations=2;replan_samples=8;elites=4]"


@pytest.fixture(scope="module")
def untrained_checkpoint(tmp_path_factory):
    """A real (untrained) CDNA checkpoint written by the model package: it exercises the
    whole predict_flows -> score_cdna path; planning quality is not what this tests."""
    import torch

    from vfmpc.model.cdna import CDNA, CDNAConfig
    from vfmpc.model.checkpoint import save_weights

    torch.manual_seed(0)
    config = CDNAConfig(image_size=64, width=0.125)
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    save_weights(path, config, CDNA(config).state_dict())
    return str(path)


def cli_args(**overrides) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    argv = []
    for key, value in overrides.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv += [flag]
        elif isinstance(value, list):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    return parser.parse_args(argv)


def test_eval_cli_writes_the_table_json_and_gifs(tmp_path, untrained_checkpoint, capsys):
    out = tmp_path / "r.json"
    args = cli_args(
        tasks="default", limit=1, steps=3, methods=f"initial,{SMALL_MPC},{SMALL_ORACLE}",
        checkpoint=untrained_checkpoint, json=out, gif=tmp_path / "gifs", quiet=True,
    )
    assert harness.run(args) == 0
    printed = capsys.readouterr().out
    assert "final dist (px, truth)" in printed and "total/model" in printed
    data = json.loads(out.read_text())
    assert set(data["methods"]) == {"initial", SMALL_MPC, SMALL_ORACLE}
    for entry in data["methods"].values():
        assert set(entry["final_distance"]) >= {"mean", "std"}
        (row,) = entry["per_task"]
        assert row["task"] == "push00" and row["repeat"] == 0 and row["steps"] == 3
        assert len(row["distance_per_step"]) == 4
        assert row["initial"] == pytest.approx(row["distance_per_step"][0])
        assert row["final"] == pytest.approx(row["distance_per_step"][-1])
    initial = data["methods"]["initial"]["per_task"][0]
    assert initial["final"] == pytest.approx(initial["initial"], abs=0.05)  # nothing moved
    timing = data["timing"][SMALL_MPC]
    assert timing["first_plan"]["samples"] == 8 and timing["first_plan"]["iterations"] == 2
    assert timing["replan"]["count"] == 2
    for key in ("model_ms", "scoring_ms", "cem_ms", "flow_ms", "total_ms", "total_over_model"):
        assert timing["replan"][key] >= 0.0
    import imageio.v2 as imageio

    for label in ("initial", SMALL_MPC):
        gif = tmp_path / "gifs" / harness._safe_name(label) / "push00_r0.gif"
        frames = imageio.mimread(gif)
        assert len(frames) == 4  # the start and one frame per step
    mpc_frame = imageio.mimread(tmp_path / "gifs" / harness._safe_name(SMALL_MPC) / "push00_r0.gif")[0]
    initial_frame = imageio.mimread(tmp_path / "gifs" / "initial" / "push00_r0.gif")[0]
    assert mpc_frame.shape[1] > initial_frame.shape[1]  # + predicted frames and heatmap
    assert not (tmp_path / "r.partial.jsonl").exists()


def test_evaluation_resumes_from_finished_episodes(tmp_path, monkeypatch):
    suite = load_tasks("default")
    suite = TaskSuite(suite.name, suite.image_size, suite.tasks[:2], "")
    methods = parse_methods("initial,random")
    partial = tmp_path / "p.jsonl"
    config = EvalConfig(steps=2)
    first = evaluate(suite, methods, config=config, partial_path=partial, progress=False)
    assert len(partial.read_text().splitlines()) == 4

    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished episode ran again")

    monkeypatch.setattr(harness, "run_episode", must_not_run)
    again = evaluate(suite, methods, config=config, partial_path=partial, progress=False)
    assert again == json.loads(json.dumps(first))
    # A different evaluation (other settings) does not reuse them.
    with pytest.raises(AssertionError, match="ran again"):
        evaluate(suite, methods, config=EvalConfig(steps=3), partial_path=partial, progress=False)


def test_repeats_are_reproducible_and_differ_by_seed():
    suite = load_tasks("default")
    suite = TaskSuite(suite.name, suite.image_size, suite.tasks[:1], "")
    methods = parse_methods("random")
    config = EvalConfig(steps=4)
    a = evaluate(suite, methods, repeats=2, seed=1, config=config, progress=False)["random"]
    b = evaluate(suite, methods, repeats=2, seed=1, config=config, progress=False)["random"]
    assert [r["final"] for r in a] == [r["final"] for r in b]
    assert a[0]["final"] != a[1]["final"]


def test_method_specs_parse_and_fail_clearly():
    specs = parse_methods("initial,visual_mpc[cost=distance;neighbourhood=1.5],visual_mpc,servo[tracker=oracle]")
    assert [s.label for s in specs] == [
        "initial", "visual_mpc[cost=distance;neighbourhood=1.5]", "visual_mpc", "servo[tracker=oracle]",
    ]
    assert specs[1].visual == VisualMPCOptions(cost="distance", neighbourhood=1.5)
    assert specs[2].visual == VisualMPCOptions() and specs[2].schedule == CEMSchedule()
    assert specs[3].tracker == "oracle" and specs[0].tracker == "flow"
    tuned = parse_methods("visual_mpc[action_limit=0.4;step_weights=0.5:0.5:1],oracle_mpc[action_limit=1]")
    assert tuned[0].schedule == CEMSchedule(action_limit=0.4)
    assert tuned[0].visual.step_weights == (0.5, 0.5, 1.0)
    assert tuned[0].label == "visual_mpc[action_limit=0.4;step_weights=0.5:0.5:1]"
    assert tuned[1].schedule == CEMSchedule(action_limit=1.0)
    # Options a spec leaves out come from the defaults (the CLI's --cost, --goal-sigma, --tracker).
    (spec,) = parse_methods("visual_mpc", EvalConfig(goal_sigma=2.0, tracker="oracle"))
    assert spec.visual.goal_sigma == 2.0 and spec.tracker == "oracle" and spec.label == "visual_mpc"
    (spec,) = parse_methods("visual_mpc[cost=distance;goal_sigma=0]", EvalConfig(goal_sigma=2.0))
    assert spec.visual == VisualMPCOptions(cost="distance")
    for bad, message in [
        ("teleport", "unknown method"),
        ("visual_mpc[cost=hinge]", "expected logprob or distance"),
        ("visual_mpc[cost=distance;goal_sigma=1]", r"visual_mpc\[cost=distance;goal_sigma=1.0\]: goal_sigma: .*cost=logprob"),
        ("servo[tracker=camera]", "expected one of flow, flow_v1, oracle"),
        ("visual_mpc[horizon=2;step_weights=1:1:1]", "one weight per horizon step"),
        ("random[cost=distance]", "takes no options"),
        ("visual_mpc[first_samples=many]", "bad value"),
        ("visual_mpc[tracker]", "key=value"),
        ("visual_mpc[step_weights=1:x]", "bad value"),
        ("servo[action_limit=0.5]", "no option"),
        ("oracle_mpc[keep_elites=2]", r"oracle_mpc\[keep_elites=2.0\]: keep_elites: expected a share"),
        ("visual_mpc[replan_samples=0]", "replan_samples"),
        ("initial,initial", "duplicate"),
        ("", "no method"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_methods(bad)


def test_cli_rejects_bad_arguments(capsys):
    assert harness.run(cli_args(tasks="nowhere.json", quiet=True)) == 2
    assert "neither a built-in suite" in capsys.readouterr().err
    assert harness.run(cli_args(methods="initial,fly", quiet=True)) == 2
    assert harness.run(cli_args(methods="initial", limit=0, quiet=True)) == 2
    assert harness.run(cli_args(methods="visual_mpc[cost=distance;goal_sigma=1]", quiet=True)) == 2
    assert "only applies to cost=logprob" in capsys.readouterr().err
    assert harness.run(cli_args(methods="initial", goal_sigma=-1, quiet=True)) == 2
    assert harness.run(cli_args(methods="initial", steps=0, quiet=True)) == 2
    assert "steps: expected >= 1" in capsys.readouterr().err


def test_a_bad_method_option_fails_before_any_episode_runs():
    # Specs built directly (as a library caller may) check their settings when made ...
    with pytest.raises(ValueError, match="keep_elites: expected a share"):
        MethodSpec("oracle_mpc", CEMSchedule(keep_elites=2.0))
    with pytest.raises(ValueError, match="one weight per horizon step"):
        MethodSpec("visual_mpc", CEMSchedule(horizon=2), VisualMPCOptions(step_weights=(1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="tracker"):
        MethodSpec("servo", tracker="camera")
    assert MethodSpec("oracle_mpc").label == "oracle_mpc"
    # ... and evaluate builds every method before running any episode.
    suite = load_tasks("default")
    ran = []
    with pytest.raises(ValueError, match=r"methods: visual_mpc: checkpoint: visual_mpc needs a video prediction model"):
        evaluate(suite, [MethodSpec("initial"), MethodSpec("visual_mpc")], config=EvalConfig(steps=1), progress=False,
                 on_episode=lambda label, record, trace: ran.append(label))
    with pytest.raises(ValueError, match="no option"):
        parse_methods("initial,oracle_mpc[horizon=3;step_weights=1:1]")
    assert ran == []  # "initial" comes first in the list, yet none of its episodes ran


def test_angle_metrics_on_a_rotate_task():
    suite = load_tasks("rotate")
    suite = TaskSuite(suite.name, suite.image_size, suite.tasks[:1], "")
    results = evaluate(suite, parse_methods("initial"), config=EvalConfig(steps=2), progress=False)
    (row,) = results["initial"]
    assert row["angle_error_final_deg"] == pytest.approx(row["angle_error_initial_deg"], abs=0.5)
    assert abs(row["achieved_rotation_deg"]) < 0.5 and row["right_way"] is False
    assert np.isfinite(row["commanded_rotation_deg"]) and abs(row["commanded_rotation_deg"]) > 10


def test_report_merges_results_of_the_same_suite(tmp_path, capsys):
    suite = load_tasks("default")
    suite = TaskSuite(suite.name, suite.image_size, suite.tasks[:1], "")
    from vfmpc.eval.report import summarize

    parts = []
    for i, method in enumerate(("initial", "random")):
        results = evaluate(suite, parse_methods(method), config=EvalConfig(steps=2), progress=False)
        path = tmp_path / f"{i}.json"
        path.write_text(json.dumps(summarize(results, suite="default", checkpoint="x")))
        parts.append(path)
    out = tmp_path / "merged.json"
    assert harness.run(cli_args(report=parts, json=out)) == 0
    merged = json.loads(out.read_text())
    assert set(merged["methods"]) == {"initial", "random"}
    assert "random" in capsys.readouterr().out
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"suite": "rotate", "methods": {}}))
    assert harness.run(cli_args(report=[parts[0], other])) == 2


def test_method_options_reach_the_controllers():
    """Options in the spec set the controller; options left out keep its own defaults."""

    class Predictor:
        image_size, action_dim = 64, 2

        def predict_flows(self, images, states, actions):  # never called here
            raise AssertionError

    task = load_tasks("default").tasks[0]
    tuned, plain, oracle = parse_methods(
        "visual_mpc[neighbourhood=0;action_limit=0.3;step_weights=0:0:1],visual_mpc,oracle_mpc[action_limit=1]"
    )
    mpc = make_controller(tuned, task, Predictor(), seed=0)
    assert mpc.neighbourhood == 0.0 and mpc.schedule.action_limit == 0.3
    assert mpc.planner.high == pytest.approx([0.3, 0.3]) and list(mpc.step_weights) == [0.0, 0.0, 1.0]
    default = make_controller(plain, task, Predictor(), seed=0)
    assert default.neighbourhood == 2.0 and default.schedule.action_limit == 0.5 and default.step_weights is None
    assert make_controller(oracle, task, None, seed=0).planner.high == [1.0, 1.0]
    # Plan pictures only when GIFs are written (evaluate passes record=bool(gif_dir)).
    assert default.record and not make_controller(plain, task, Predictor(), seed=0, record=False).record
    with pytest.raises(ValueError, match="action_limit"):
        parse_methods("visual_mpc[action_limit=2]")


def test_final_error_splits_along_and_across_the_push():
    start, goal = np.array([[10.0, 10.0]]), np.array([[10.0, 15.0]])
    split = along_across(start, goal, np.array([[11.0, 16.0]]))
    assert split["final_along"] == [pytest.approx(1.0)]  # one pixel past the goal
    assert [abs(v) for v in split["final_across"]] == [pytest.approx(1.0)]
    short = along_across(start, goal, np.array([[10.0, 13.5]]))
    assert short["final_along"] == [pytest.approx(-1.5)] and short["final_across"] == [pytest.approx(0.0)]
    assert along_across(start, start, start) == {}  # no direction: nothing to split
    # Two ends pushed opposite ways, both ending 1 px short: the signed errors do not cancel.
    ends = along_across(np.array([[10.0, 10.0], [10.0, 20.0]]), np.array([[10.0, 5.0], [10.0, 25.0]]),
                                 np.array([[10.0, 6.0], [10.0, 24.0]]))
    assert ends["final_along"] == [pytest.approx(-1.0), pytest.approx(-1.0)]
    from vfmpc.eval.report import format_table, summarize

    records = [{"task": "t", "initial": 5.0, "final": 1.8, "final_flow": 1.8, "tracking_error_final": 0.1,
                "tracking_error_max": 0.2, **s} for s in (split, short)]
    summary = summarize({"m": records})
    assert summary["methods"]["m"]["final_error_along"]["mean"] == pytest.approx(1.25)
    assert "1.25 / 0.50" in format_table(summary)
    two = summarize({"m": [{**records[0], "final_along": [1.0, -3.0], "final_across": [0.5, -0.5]}]})
    assert two["methods"]["m"]["final_error_along"]["mean"] == pytest.approx(2.0)
