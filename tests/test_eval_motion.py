"""Designated-pixel motion scores (vfmpc.eval.motion, ``vfmpc model-eval --tasks``): the
arithmetic on hand-made windows with a known flow, the scripted rollouts, the CLI."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vfmpc.eval.motion import MotionWindow, record_rollouts, score_motion, transform_motions
from vfmpc.eval.tasks import TaskSuite, load_tasks

from test_control_mpc import GAIN, SIZE, DenseShiftPredictor, ShiftPredictor, shift_kernel


class FrozenPredictor(ShiftPredictor):
    """Predicts that nothing moves, whatever the action."""

    def predict_flows(self, context_images, context_states, actions):
        return super().predict_flows(context_images, context_states, np.zeros_like(actions))


def window(start, true_move, actions) -> MotionWindow:
    """A window whose pixel moves by ``true_move`` in all, evenly over its steps."""
    start = np.array([start], np.float64)
    move = np.asarray(true_move, np.float64)
    return MotionWindow("t", 0, np.zeros((2, SIZE, SIZE, 3), np.uint8), np.zeros((2, 3), np.float32),
                        np.asarray(actions, np.float32), start, start + move, first=start + move / len(actions))


H = 3
PUSH = [[0.0, 1.0]] * H  # ShiftPredictor: GAIN px per step along +col -> 4.5 px in all
WINDOWS = [
    window([10.0, 10.0], [0.0, GAIN * H], PUSH),        # predicted exactly
    window([16.0, 8.0], [0.0, 2 * GAIN * H], PUSH),     # truly twice as far: half predicted
    window([20.0, 20.0], [0.2, 0.0], np.zeros((H, 2))),  # below min_motion: only in "all"
]


def test_scores_of_a_known_flow():
    result = score_motion(ShiftPredictor(), WINDOWS)
    moving, every = result["moving"], result["all"]
    assert moving["points"] == 2 and every["points"] == 3 and result["windows"] == 3 and result["horizon"] == H
    assert moving["true_motion"] == pytest.approx(1.5 * GAIN * H)
    assert moving["error"] == pytest.approx(GAIN * H / 2, abs=1e-4)  # 0 and 4.5 px
    assert moving["motion_ratio"] == pytest.approx(GAIN * H * 2 / (3 * GAIN * H), abs=1e-5)
    assert moving["lateral"] == pytest.approx(0.0, abs=1e-4)
    assert moving["stay"] == pytest.approx(moving["true_motion"])
    assert every["error"] == pytest.approx((0 + GAIN * H + 0.2) / 3, abs=1e-4)


def test_a_dna_model_scores_as_the_same_flow_given_as_cdna():
    """Motion and ranking scores push the pixels through score_dense/propagate_dense for a DNA
    model; the same flow as CDNA kernels must score alike. A DNA model has no shared
    transforms, so its first-step diagnosis is empty."""
    from vfmpc.eval.motion import score_ranking

    cdna, dna = score_motion(ShiftPredictor(), WINDOWS), score_motion(DenseShiftPredictor(), WINDOWS)
    for part in ("moving", "all"):
        for key in ("error", "motion_ratio", "lateral"):
            assert dna[part][key] == pytest.approx(cdna[part][key], abs=1e-5)
    assert cdna["first_step"]["points"] > 0 and dna["first_step"] == {"points": 0}
    step = GAIN * 0.5 * H
    w = graded_window([12.0, 12.0], [12.0 + step, 12.0 - step])
    for cost in ("logprob", "distance"):
        a, b = score_ranking(ShiftPredictor(), [w], cost=cost), score_ranking(DenseShiftPredictor(), [w], cost=cost)
        assert b["regret"] == pytest.approx(a["regret"], abs=1e-9) and b["spearman"] == pytest.approx(a["spearman"])


def test_first_step_diagnosis_separates_wrong_masks_from_wrong_kernels():
    # ShiftPredictor: one kernel (mask 1 everywhere) moving GAIN px per step along the action
    shifted = score_motion(ShiftPredictor(), WINDOWS)["first_step"]
    assert shifted["points"] == 2  # the third window moves 0.2/3 px in its first step
    assert shifted["true_motion"] == pytest.approx(1.5 * GAIN)
    assert shifted["still_share"] == pytest.approx(0.0, abs=1e-6)
    assert shifted["best_transform_ratio"] == pytest.approx(2 / 3, abs=1e-5)  # right once, half the other time
    # a model whose every transform keeps content still: all weight on still transforms
    frozen = score_motion(FrozenPredictor(), WINDOWS)["first_step"]
    assert frozen["still_share"] == pytest.approx(1.0) and frozen["best_transform_ratio"] == pytest.approx(0.0, abs=1e-6)
    # windows without a first-step truth (hand-made, or from older code) are left out of it
    bare = [MotionWindow(w.task, w.step, w.images, w.states, w.actions, w.start, w.end) for w in WINDOWS]
    assert score_motion(ShiftPredictor(), bare)["first_step"] == {"points": 0}


def test_transform_motions_follow_the_flow_operator_convention():
    shifts = np.array([[1.0, -2.0], [0.5, 0.25], [0.0, 0.0]])
    kernels = np.stack([shift_kernel(d) for d in shifts])
    moves = transform_motions(kernels)
    np.testing.assert_allclose(moves, np.vstack([[0.0, 0.0], shifts]), atol=1e-6)  # channel 0: identity
    np.testing.assert_allclose(transform_motions(2.0 * kernels), moves, atol=1e-6)  # unnormalised kernels too


def test_sideways_and_backwards_predictions():
    back = [[0.0, -1.0]] * H  # the model sends the pixel 4.5 px the other way
    side = [[1.0, 0.0]] * H  # ... or 4.5 px across the true motion
    true_move = [0.0, GAIN * H]
    backwards = score_motion(ShiftPredictor(), [window([10.0, 16.0], true_move, back)])["moving"]
    assert backwards["motion_ratio"] == pytest.approx(-1.0, abs=1e-4)
    assert backwards["error"] == pytest.approx(2 * GAIN * H, abs=1e-3) and backwards["lateral"] == pytest.approx(0.0, abs=1e-3)
    sideways = score_motion(ShiftPredictor(), [window([10.0, 10.0], true_move, side)])["moving"]
    assert sideways["motion_ratio"] == pytest.approx(0.0, abs=1e-4)
    assert sideways["lateral"] == pytest.approx(GAIN * H, abs=1e-3)
    assert sideways["error"] == pytest.approx(np.hypot(GAIN * H, GAIN * H), abs=1e-3)


def test_a_model_that_predicts_no_motion_scores_like_staying_put():
    result = score_motion(FrozenPredictor(), WINDOWS)
    for part in ("moving", "all"):
        assert result[part]["error"] == pytest.approx(result[part]["stay"], abs=1e-4)
    assert result["moving"]["motion_ratio"] == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError, match="windows"):
        score_motion(ShiftPredictor(), [])


@pytest.fixture(scope="module")
def short_suite() -> TaskSuite:
    suite = load_tasks("default")
    return dataclasses.replace(suite, tasks=tuple(dataclasses.replace(t, steps=5) for t in suite.tasks[:1]))


def test_rollout_windows_chain_frames_and_ground_truth(short_suite):
    windows = record_rollouts(short_suite, horizon=2)
    assert [w.step for w in windows] == [0, 1, 2, 3]  # 5 steps, horizon 2
    first = windows[0]
    assert first.images.shape == (2, 64, 64, 3) and first.images.dtype == np.uint8
    assert np.array_equal(first.images[0], first.images[1])  # frame 0 repeated, as VisualMPC does
    assert first.actions.shape == (2, 2) and first.states.shape == (2, 3)
    for a, b in zip(windows, windows[1:]):
        assert np.array_equal(a.images[1], b.images[0])
        np.testing.assert_array_equal(a.actions[1], b.actions[0])
    for a, b in zip(windows, windows[2:]):
        np.testing.assert_allclose(a.end, b.start)
    for a, b in zip(windows, windows[1:]):
        np.testing.assert_allclose(a.first, b.start)  # one step on
    # the servo pushes the object: its pixel moves over the rollout
    assert np.linalg.norm(windows[-1].end - first.start) > 1.0
    with pytest.raises(ValueError, match="horizon"):
        record_rollouts(short_suite, horizon=0)
    with pytest.raises(ValueError, match="speed"):
        record_rollouts(short_suite, speed=0.0)
    slow = record_rollouts(short_suite, horizon=2, speed=0.5)
    np.testing.assert_allclose(slow[0].actions[0], 0.5 * first.actions[0], rtol=1e-6)  # same first step


def test_model_eval_tasks_scores_several_checkpoints_on_the_same_rollouts(tmp_path, short_suite, capsys):
    import shutil

    from vfmpc.cli import main
    from vfmpc.model.checkpoint import resolve_checkpoint

    tasks = tmp_path / "short.json"
    tasks.write_text(json.dumps(short_suite.to_dict()))
    copy = tmp_path / "copy.pt"
    shutil.copy(resolve_checkpoint("default"), copy)
    out = tmp_path / "motion.json"
    assert main(["model-eval", "--tasks", str(tasks), "--checkpoint", f"default,{copy}", "--horizons", "2",
                 "--json", str(out), "--gif", str(tmp_path / "pics"), "--gif-count", "3"]) == 0
    printed = capsys.readouterr().out
    assert "ratio" in printed and "copy.pt" in printed
    data = json.loads(out.read_text())
    assert list(data["checkpoints"]) == ["default", str(copy)]
    scores, again = data["checkpoints"]["default"], data["checkpoints"][str(copy)]
    assert scores["horizon"] == 2 and scores["windows"] == 4 and scores["all"]["points"] == 4
    assert np.isfinite(scores["all"]["error"])
    assert scores == again  # the same weights on the same rollouts
    import imageio.v3 as iio

    sheet = iio.imread(tmp_path / "pics" / "motion.png")
    assert sheet.shape[1] == 3 * 160 and sheet.shape[0] == 3 * (160 + 16)  # frame + 2 models, 3 rows
    for argv, message in ((["--checkpoint", "default,default"], "listed twice"),
                          (["--rollout-speed", "0"], "--rollout-speed"),
                          (["--gif", str(tmp_path / "p2"), "--gif-count", "0"], "--gif-count")):
        assert main(["model-eval", "--tasks", str(tasks), "--json", str(out), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("vfmpc model-eval: error: ") and message in err and err.count("\n") == 1, err
    with pytest.raises(SystemExit):
        main(["model-eval", "--tasks", str(tasks), "--data", str(tmp_path), "--json", str(out)])
    assert "not allowed with" in capsys.readouterr().err


# --- choosing among actions (score_ranking, --rank-actions) ---------------------------------

def graded_window(start, goal, physics_sign: float = 1.0, n: int = 3) -> MotionWindow:
    """A window whose action grid's true outcomes follow ShiftPredictor's motion times
    ``physics_sign`` (-1: the world moves the other way from what the model predicts)."""
    from vfmpc.eval.motion import action_grid_sequences

    w = window(start, [0.0, 0.0], np.zeros((H, 2)))
    w.choices = action_grid_sequences(n, H)
    w.goals = np.array([goal], np.float64)
    w.choice_ends = w.start[None] + physics_sign * GAIN * w.choices.sum(axis=1)[:, None, :]
    return w


def test_a_model_that_is_right_chooses_the_best_action():
    from vfmpc.eval.motion import score_ranking

    step = GAIN * 0.5 * H  # the grid's corner actions move 2.25 px per axis
    w = graded_window([12.0, 12.0], [12.0 + step, 12.0 - step])
    true = np.linalg.norm(w.choice_ends[:, 0] - w.goals[0], axis=1)
    for cost in ("logprob", "distance"):
        result = score_ranking(ShiftPredictor(), [w], cost=cost)
        assert result["decisive"] == 1 and result["windows"] == 1 and result["choices"] == 9
        assert result["regret"] == pytest.approx(0.0, abs=1e-9)
        assert result["random_regret"] == pytest.approx(true.mean() - true.min())
        assert result["spearman"] > 0.5
    backwards = score_ranking(ShiftPredictor(), [graded_window([12.0, 12.0], [12.0 + step, 12.0 - step], -1.0)],
                              cost="distance")
    assert backwards["regret"] == pytest.approx(true.max() - true.min())  # picks the worst
    assert backwards["spearman"] < -0.5


def test_a_model_that_predicts_nothing_has_no_ranking_and_flat_windows_are_left_out():
    from vfmpc.eval.motion import score_ranking

    frozen_window = graded_window([12.0, 12.0], [14.0, 10.0])
    for cost in ("logprob", "distance"):
        frozen = score_ranking(FrozenPredictor(), [frozen_window], cost=cost)
        assert frozen["spearman"] == 0.0 and frozen["all_tied"] == 1  # every score ties ...
        assert frozen["regret"] == pytest.approx(frozen["random_regret"])  # ... so the pick is a coin toss
    flat = graded_window([12.0, 12.0], [14.0, 10.0])
    flat.choice_ends[:] = flat.start[None]  # nothing the planner does moves the pixel
    result = score_ranking(ShiftPredictor(), [flat])
    assert result["decisive"] == 0 and "regret" not in result
    with pytest.raises(ValueError, match="action grid"):
        score_ranking(ShiftPredictor(), WINDOWS)


def test_rollouts_with_an_action_grid_restore_the_simulator(short_suite):
    from vfmpc.eval.motion import action_grid_sequences

    plain = record_rollouts(short_suite, horizon=2)
    graded = record_rollouts(short_suite, horizon=2, action_grid=3)
    assert len(plain) == len(graded) == 4
    for a, b in zip(plain, graded):  # the grid's rollouts leave the scripted push unchanged
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_allclose(a.end, b.end)
    w = graded[0]
    assert w.choices.shape == (9, 2, 2) and w.choice_ends.shape == (9, 1, 2) and w.goals.shape == (1, 2)
    np.testing.assert_allclose(w.choice_ends[4], w.start, atol=0.02)  # the grid's centre holds still (the object settles by ~0.003 px)
    assert np.abs(w.choices).max() == pytest.approx(0.5)  # the planner's default action box
    assert np.ptp(np.linalg.norm(np.concatenate([g.choice_ends[:, 0] for g in graded]) - w.goals[0], axis=1)) > 0.1
    for bad in (1, True, 2.5):
        with pytest.raises(ValueError, match="action_grid"):
            action_grid_sequences(bad, 2)


def test_model_eval_rank_actions_reports_regret(tmp_path, short_suite, capsys):
    from vfmpc.cli import main

    tasks = tmp_path / "short.json"
    tasks.write_text(json.dumps(short_suite.to_dict()))
    out = tmp_path / "rank.json"
    assert main(["model-eval", "--tasks", str(tasks), "--horizons", "2", "--rank-actions", "3",
                 "--rollout-speed", "0.5", "--json", str(out)]) == 0
    assert "regret px" in capsys.readouterr().out
    ranking = json.loads(out.read_text())["checkpoints"]["default"]["ranking"]
    assert ranking["choices"] == 9 and ranking["windows"] == 4 and ranking["neighbourhood"] == 2.0
    assert ranking["decisive"] > 0  # the servo's push: where the pusher goes matters
    assert ranking["regret"] >= 0.0 and -1.0 <= ranking["spearman"] <= 1.0
    assert main(["model-eval", "--tasks", str(tasks), "--rank-actions", "1", "--json", str(out)]) == 2
    assert capsys.readouterr().err.startswith("vfmpc model-eval: error: --rank-actions: expected 0 (off)")
