"""``vfmpc eval --compare``: paired per-task differences and their bootstrap intervals."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from vfmpc.eval import harness
from vfmpc.eval.compare import compare_methods, format_comparison


def results(finals: dict[str, list[float]], label: str = "visual_mpc", suite: str = "tune") -> dict:
    per_task = [{"task": t, "repeat": i, "initial": 5.0, "final": v}
                for t, values in finals.items() for i, v in enumerate(values)]
    return {"suite": suite, "checkpoint": "ck", "methods": {label: {"per_task": per_task}}}


def test_the_difference_is_the_mean_of_per_task_differences():
    a = results({"t0": [1.0, 1.0], "t1": [3.0, 3.0, 3.0]})
    b = results({"t0": [0.5, 0.5], "t1": [3.5, 3.5, 3.5]}, label="servo")
    out = compare_methods(a, b, "visual_mpc", "servo", resamples=500)
    assert [r["difference"] for r in out["per_task"]] == [-0.5, 0.5]
    assert out["difference"]["mean"] == 0.0
    assert out["a"]["mean"] == 2.0 and out["b"]["mean"] == 2.0
    # no spread within a task: resampling episodes cannot move the figure
    assert out["difference"]["ci95_repeats"] == [0.0, 0.0]
    # resampling the tasks can: all-t0 gives -0.5, all-t1 +0.5
    lo, hi = out["difference"]["ci95_tasks"]
    assert lo == pytest.approx(-0.5) and hi == pytest.approx(0.5)


def test_episode_interval_matches_the_normal_approximation():
    rng = np.random.default_rng(3)
    tasks = [f"t{i}" for i in range(8)]
    a_f = {t: list(rng.normal(2.0 + i, 1.0, size=40)) for i, t in enumerate(tasks)}
    b_f = {t: list(rng.normal(1.5 + i, 0.5, size=30)) for i, t in enumerate(tasks)}
    out = compare_methods(results(a_f), results(b_f), "visual_mpc", "visual_mpc", resamples=20_000, seed=1)
    # the plug-in standard error of a mean over tasks of differences of means
    se = np.sqrt(sum(np.var(a_f[t]) / 40 + np.var(b_f[t]) / 30 for t in tasks)) / len(tasks)
    lo, hi = out["difference"]["ci95_repeats"]
    assert (hi - lo) / 2 == pytest.approx(1.96 * se, rel=0.08)
    assert lo < out["difference"]["mean"] < hi
    assert out["difference"]["mean"] == pytest.approx(np.mean([np.mean(b_f[t]) - np.mean(a_f[t]) for t in tasks]))
    # the tasks differ in difficulty, not in the difference: the task interval is wider but similar
    lo_t, hi_t = out["difference"]["ci95_tasks"]
    assert lo_t <= lo + 1e-9 and hi_t >= hi - 1e-9
    text = format_comparison(out)
    assert "B is closer" in text and "mean over tasks" in text


def test_same_seed_same_intervals_other_seed_other_intervals():
    rng = np.random.default_rng(0)
    a = results({f"t{i}": list(rng.random(5)) for i in range(4)})
    b = results({f"t{i}": list(rng.random(5)) for i in range(4)})
    one = compare_methods(a, b, "visual_mpc", "visual_mpc", resamples=1000, seed=7)
    two = compare_methods(a, b, "visual_mpc", "visual_mpc", resamples=1000, seed=7)
    three = compare_methods(a, b, "visual_mpc", "visual_mpc", resamples=1000, seed=8)
    assert one == two
    assert one["difference"]["ci95_repeats"] != three["difference"]["ci95_repeats"]


def test_comparisons_that_make_no_sense_fail_clearly():
    a = results({"t0": [1.0], "t1": [2.0]})
    with pytest.raises(ValueError, match="suite 'rotate' differs"):
        compare_methods(a, results({"t0": [1.0], "t1": [2.0]}, suite="rotate"), "visual_mpc", "visual_mpc")
    with pytest.raises(ValueError, match=r"B: no method 'servo'; it has visual_mpc"):
        compare_methods(a, a, "visual_mpc", "servo")
    with pytest.raises(ValueError, match=r"only in A: \['t1'\]; only in B: none"):
        compare_methods(a, results({"t0": [1.0]}), "visual_mpc", "visual_mpc")
    with pytest.raises(ValueError, match="non-finite"):
        compare_methods(a, results({"t0": [float("nan")], "t1": [2.0]}), "visual_mpc", "visual_mpc")
    with pytest.raises(ValueError, match="resamples"):
        compare_methods(a, a, "visual_mpc", "visual_mpc", resamples=10)
    with pytest.raises(ValueError, match="no 'methods'"):
        compare_methods(a, {"suite": "tune"}, "visual_mpc", "visual_mpc")


def cli(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_compares_files_and_writes_json(tmp_path, capsys):
    a = results({"t0": [2.0, 2.2], "t1": [3.0, 3.4]})
    b = results({"t0": [1.0, 1.1], "t1": [2.0, 2.1]})
    b["methods"]["servo"] = results({"t0": [0.9], "t1": [1.0]}, label="servo")["methods"]["servo"]
    pa, pb, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "cmp.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert harness.run(cli("--compare", str(pa), str(pb), "--json", str(out), "--resamples", "500")) == 0
    text = capsys.readouterr().out
    assert "B - A = -1.10 px" in text and "B is closer" in text
    saved = json.loads(out.read_text())["comparisons"]
    assert len(saved) == 1 and saved[0]["b"]["method"] == "visual_mpc"  # only the shared label
    # two labels: A's visual_mpc against B's servo
    assert harness.run(cli("--compare", str(pa), str(pb), "--compare-methods", "visual_mpc,servo")) == 0
    assert "B = " in capsys.readouterr().out
    # errors name the flag, and nothing is written
    bad = tmp_path / "bad.json"
    assert harness.run(cli("--compare", str(pa), str(tmp_path / "missing.json"), "--json", str(bad))) == 2
    assert "compare: cannot read" in capsys.readouterr().err and not bad.exists()
    assert harness.run(cli("--compare", str(pa), str(pb), "--compare-methods", "a,b,c")) == 2
    assert "compare-methods" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(json.dumps(results({"t0": [1.0], "t1": [1.0]}, label="random")))
    assert harness.run(cli("--compare", str(pa), str(other))) == 2
    assert "share no method label" in capsys.readouterr().err
    assert harness.run(cli("--compare", str(pa), str(pb), "--report", str(pa))) == 2
    assert "cannot be combined" in capsys.readouterr().err
    assert harness.run(cli("--tasks", "default", "--resamples", "500")) == 2
    assert "only apply with --compare" in capsys.readouterr().err
    # files that are JSON but not results: errors name the file, no traceback
    for content, message in (([1, 2], "not a results JSON"), ({"suite": "tune"}, "not a results JSON"),
                             (results({"t0": [1.0]}) | {"methods": {"visual_mpc": {"per_task": [{"task": "t0", "final": None}]}}},
                              r"per_task\[0\] has no task name or numeric 'final'")):
        odd = tmp_path / "odd.json"
        odd.write_text(json.dumps(content))
        assert harness.run(cli("--compare", str(pa), str(odd))) == 2
        err = capsys.readouterr().err
        assert "odd.json" in err and __import__("re").search(message, err), err


def test_single_episode_tasks_are_flagged():
    a = results({"t0": [1.0, 1.4], "t1": [2.0, 2.6]})
    b = results({"t0": [0.5], "t1": [1.5]}, label="servo")
    out = compare_methods(a, b, "visual_mpc", "servo", resamples=500)
    assert out["single_episode_tasks"] == {"a": 0, "b": 2}
    assert "B has one episode in 2 of 2 tasks" in format_comparison(out)


def test_single_episode_sides_enter_the_episode_interval_as_constants():
    a = results({"t0": [1.0, 3.0, 2.0, 4.0]})
    b = results({"t0": [0.5]}, label="servo")
    out = compare_methods(a, b, "visual_mpc", "servo", resamples=2000)
    lo, hi = out["difference"]["ci95_repeats"]
    # B - A = 0.5 - (a resampled mean of A), and those means lie in [1, 4]
    assert out["difference"]["mean"] == -2.0
    assert -3.5 <= lo < -2.0 < hi <= -0.5
    one_each = compare_methods(results({"t0": [1.0]}), results({"t0": [0.5]}), "visual_mpc", "visual_mpc")
    assert one_each["difference"]["ci95_repeats"] == [-0.5, -0.5]
