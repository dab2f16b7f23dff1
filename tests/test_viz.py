"""Pictures: GIFs play at their frame rate (the durations read back), every episode frame has
its caption (method, task, step, distance) and the legend, and ``vfmpc eval --plot`` draws the
distance per step (mean and quartile band per method)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image, ImageSequence

from vfmpc.cli import main
from vfmpc.control.controller import PlanRecord
from vfmpc.eval.episode import EpisodeTrace
from vfmpc.viz import (MIN_FRAME_WIDTH, caption_bar, distance_bands, distance_plot, encode_gif, episode_frames,
                       legend_bar, step_caption, write_gif)


def durations_ms(path) -> list[int]:
    with Image.open(path) as gif:
        return [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]


def test_gifs_play_at_their_frame_rate(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(5)]
    for fps, ms in ((4.0, 250), (10.0, 100), (2.5, 400)):
        write_gif(tmp_path / "movie.gif", frames, fps=fps)
        assert durations_ms(tmp_path / "movie.gif") == [ms] * 5
        with Image.open(tmp_path / "movie.gif") as gif:
            assert gif.info["loop"] == 0  # loops for ever
    assert (tmp_path / "movie.gif").read_bytes() == encode_gif(frames, 2.5)
    for bad in (0.0, -1.0, float("nan"), 100.0):
        with pytest.raises(ValueError, match="fps"):
            encode_gif(frames, bad)


def synthetic_trace(steps: int = 3, plans: bool = False) -> EpisodeTrace:
    rng = np.random.default_rng(1)
    trace = EpisodeTrace(goals=np.array([[13.0, 14.0]]))
    for t in range(steps + 1):
        truth = np.array([[10.0 + t, 10.0]])  # distance to the goal: |(3 - t, 4)|
        trace.add(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), truth, truth + 0.3)
    if plans:
        trace.plans = [PlanRecord(t, np.zeros((3, 2), np.float32), 0.0, np.array([[10.0 + t, 10.0]]),
                                  predicted_images=rng.random((3, 64, 64, 3), dtype=np.float32),
                                  probability=rng.random((1, 64, 64), dtype=np.float32)) for t in range(steps)]
    return trace


@pytest.mark.parametrize("plans", [False, True])
def test_every_episode_frame_has_its_caption_and_the_legend(plans):
    trace = synthetic_trace(plans=plans)
    frames = episode_frames(trace, 64, trace.goals, method="visual_mpc", task="push00 r0")
    assert len(frames) == 4 and len({f.shape for f in frames}) == 1
    width = frames[0].shape[1]
    assert width >= MIN_FRAME_WIDTH and (width > MIN_FRAME_WIDTH) == plans  # plan panels widen it
    for t, frame in enumerate(frames):
        distance = float(np.hypot(3 - t, 4))  # by hand, from synthetic_trace
        caption = caption_bar(width, step_caption("visual_mpc", "push00 r0", t, 3, distance))
        legend = legend_bar(width)
        assert np.array_equal(frame[: len(caption)], caption), t
        assert np.array_equal(frame[-len(legend):], legend), t
    assert not np.array_equal(frames[0][:30], frames[1][:30])  # the step and the distance change


def test_the_caption_names_method_task_step_and_distance():
    assert step_caption("visual_mpc", "push00 r0", 3, 15, 2.5) == ["visual_mpc  push00 r0",
                                                                   "step 3/15   distance to goal 2.50 px"]
    assert step_caption("", "", 0, 15, None) == ["step 0/15"]
    long = caption_bar(120, ["visual_mpc[first_samples=8;first_iterations=2;replan_samples=8;elites=4] push00"])
    assert long.shape == (20, 120, 3) and long[:, -3:].max() == 24  # cut to fit, nothing drawn off the bar


def test_distance_bands_by_hand():
    bands = distance_bands([[4.0, 2.0, 0.0], [6.0, 4.0]])  # the second episode ended a step earlier
    assert bands["step"].tolist() == [0, 1, 2] and bands["count"].tolist() == [2, 2, 1]
    assert bands["mean"].tolist() == [5.0, 3.0, 0.0]
    assert bands["low"].tolist() == [4.5, 2.5, 0.0] and bands["high"].tolist() == [5.5, 3.5, 0.0]
    with pytest.raises(ValueError, match="curves"):
        distance_bands([])


def test_distance_plot_draws_one_coloured_line_per_method():
    image = distance_plot({"a": [[5.0, 4.0, 3.0]], "b": [[5.0, 2.0, 1.0], [5.0, 3.0, 0.0]]}, "suite x")
    assert image.dtype == np.uint8 and image.shape == (360, 640, 3)
    blue, orange = np.array([31, 119, 180]), np.array([255, 127, 14])  # matplotlib's first two colours
    for colour in (blue, orange):
        assert (np.abs(image.astype(int) - colour).sum(axis=2) < 30).sum() > 100
    with pytest.raises(ValueError, match="method"):
        distance_plot({})


def test_eval_gifs_play_at_4_fps_and_plot_writes_the_distances(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VFMPC_THREADS", "1")
    results, plot, gifs = tmp_path / "r.json", tmp_path / "distance.png", tmp_path / "gifs"
    assert main(["eval", "--methods", "initial,move_to_goal", "--limit", "2", "--steps", "2", "--quiet",
                 "--json", str(results), "--gif", str(gifs), "--plot", str(plot)]) == 0
    assert durations_ms(gifs / "initial" / "push00_r0.gif") == [250] * 3
    drawn = np.asarray(Image.open(plot).convert("RGB"))
    assert drawn.shape == (360, 640, 3)
    assert f"plot: {plot}" in capsys.readouterr().out
    # --report draws the same plot from the results file
    again = tmp_path / "again.png"
    assert main(["eval", "--report", str(results), "--plot", str(again)]) == 0
    assert np.array_equal(np.asarray(Image.open(again).convert("RGB")), drawn)
    capsys.readouterr()
    assert main(["eval", "--report", str(results), "--plot", str(tmp_path / "plot.jpg")]) == 2
    assert "--plot" in capsys.readouterr().err
    summary = json.loads(results.read_text())
    assert len(summary["methods"]["initial"]["per_task"][0]["distance_per_step"]) == 3


def test_encoded_pngs_decode_to_the_same_pixels(tmp_path):
    import imageio.v3 as iio

    from vfmpc.viz import encode_png, write_png

    image = np.random.default_rng(0).integers(0, 256, (17, 23, 3), dtype=np.uint8)
    assert np.array_equal(iio.imread(encode_png(image), extension=".png"), image)
    assert np.array_equal(iio.imread(write_png(tmp_path / "a.png", image)), image)
