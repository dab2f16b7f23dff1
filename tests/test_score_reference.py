"""Scores (vfmpc.score_cdna / score_dense) against a numpy reference evaluated on the full
float64 maps of the torch references, for both costs, goal_sigma, pixel and step weights."""
from __future__ import annotations

import numpy as np
import pytest

import vfmpc
from test_flow_reference import random_cdna, random_dense, torch_cdna_steps, torch_dense_steps


def bilinear_value(maps: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """maps [M, h, w], goal (row, col) -> [M] bilinearly interpolated values."""
    h, w = maps.shape[-2:]
    y0, x0 = int(np.floor(goal[0])), int(np.floor(goal[1]))
    fy, fx = goal[0] - y0, goal[1] - x0
    value = np.zeros(maps.shape[0])
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            if wy * wx > 0 and y0 + dy < h and x0 + dx < w:
                value += wy * wx * maps[:, y0 + dy, x0 + dx]
    return value


def reference_cost(maps: np.ndarray, goal: np.ndarray, cost: str, eps: float, goal_sigma: float) -> np.ndarray:
    """maps [M, h, w] (one pixel, one step) -> [M] cost, straight from the definitions."""
    h, w = maps.shape[-2:]
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    dist = np.sqrt((yy - goal[0]) ** 2 + (xx - goal[1]) ** 2)
    if cost == "logprob" and goal_sigma > 0:
        return np.log((maps * np.exp(-(dist**2) / (2 * goal_sigma**2))).sum(axis=(1, 2)) + eps)
    if cost == "logprob":
        return np.log(bilinear_value(maps, goal) + eps)
    mass = maps.sum(axis=(1, 2))
    expected = (maps * dist).sum(axis=(1, 2))
    diagonal = np.hypot(h - 1, w - 1)
    return -np.where(mass > 0, expected / np.where(mass > 0, mass, 1), diagonal)


def reference_scores(step_maps, goals, cost="logprob", eps=1e-12, goal_sigma=0.0, pixel_weights=None, step_weights=None):
    """step_maps: list over steps of [M, P, h, w] -> [M]."""
    steps, n_pix = len(step_maps), step_maps[0].shape[1]
    pw = np.ones(n_pix) if pixel_weights is None else np.asarray(pixel_weights, float)
    sw = np.eye(steps)[-1] if step_weights is None else np.asarray(step_weights, float)
    total = np.zeros(step_maps[0].shape[0])
    for t, maps in enumerate(step_maps):
        for p in range(n_pix):
            total += sw[t] * pw[p] * reference_cost(maps[:, p], goals[p], cost, eps, goal_sigma)
    return total


OPTIONS = [
    dict(cost="logprob"),
    dict(cost="logprob", eps=1e-6),
    dict(cost="logprob", goal_sigma=1.5),
    dict(cost="logprob", goal_sigma=4.0, pixel_weights=[0.5, 2.0, 1.0], step_weights=[0.2, 0.0, 1.0]),
    dict(cost="distance"),
    dict(cost="distance", pixel_weights=[1.0, 0.0, 3.0], step_weights=[1.0, 1.0, 1.0]),
    dict(cost="logprob", pixel_weights=[1.0, 1.0, 1.0], step_weights=[0.0, 1.0, 0.5]),
]


def case(seed: int, m=11, steps=3, c=4, k=5, h=14, w=17):
    rng = np.random.default_rng(seed)
    kernels, masks = random_cdna(rng, m, steps, c, k, h, w)
    pixels = np.array([[6.0, 8.0], [0.0, 16.0], [10.5, 3.25]])
    goals = np.array([[7.0, 9.0], [1.75, 15.0], [13.0, 2.0]])  # fractional, one on the border
    return kernels, masks, pixels, goals


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_cdna_scores_match_numpy_reference(options):
    kernels, masks, pixels, goals = case(11)
    got = vfmpc.score_cdna(kernels, masks, pixels, goals, **options)
    want = reference_scores(torch_cdna_steps(kernels, masks, pixels), goals, **options)
    assert got.dtype == np.float64 and got.shape == (kernels.shape[0],)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("options", OPTIONS[::2], ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_dense_scores_match_numpy_reference(options):
    rng = np.random.default_rng(12)
    flows = random_dense(rng, 9, 3, 3, 12, 10)
    pixels = np.array([[5.0, 5.0], [11.0, 0.0], [2.5, 7.5]])
    goals = np.array([[6.0, 4.0], [10.0, 1.0], [3.0, 9.0]])
    got = vfmpc.score_dense(flows, pixels, goals, **options)
    want = reference_scores(torch_dense_steps(flows, pixels), goals, **options)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_goal_far_from_support_gives_log_eps():
    # Exact logprob is flat (= log eps) when no probability reaches the goal pixel; the
    # goal_sigma form still ranks samples.
    kernels, masks, _, _ = case(13, h=40, w=40)
    pixels, goals = np.array([[5.0, 5.0]]), np.array([[35.0, 35.0]])
    exact = vfmpc.score_cdna(kernels, masks, pixels, goals, eps=1e-9)
    np.testing.assert_allclose(exact, np.log(1e-9), rtol=1e-12)
    tolerant = vfmpc.score_cdna(kernels, masks, pixels, goals, goal_sigma=10.0)
    assert np.all(tolerant > np.log(1e-12)) and np.ptp(tolerant) > 0


def test_distance_prefers_samples_that_move_towards_the_goal():
    m, h, w = 2, 15, 15
    kernels = np.zeros((m, 2, 1, 3, 3), np.float32)
    kernels[0, :, 0, 1, 0] = 1  # reads P(y, x−1): moves right
    kernels[1, :, 0, 1, 2] = 1  # moves left
    masks = np.zeros((m, 2, 2, h, w), np.float32)
    masks[:, :, 1] = 1
    pixels, goals = np.array([[7.0, 7.0]]), np.array([[7.0, 12.0]])
    dist = vfmpc.score_cdna(kernels, masks, pixels, goals, cost="distance")
    np.testing.assert_allclose(dist, [-3.0, -7.0], atol=1e-6)
    logp = vfmpc.score_cdna(kernels, masks, pixels, np.array([[7.0, 9.0]]))
    np.testing.assert_allclose(logp, [0.0, np.log(1e-12)], atol=1e-6)


def test_mass_leaving_the_image_scores_the_diagonal_for_distance():
    m, h, w = 1, 5, 6
    kernels = np.zeros((m, 3, 1, 3, 3), np.float32)
    kernels[0, :, 0, 1, 2] = 1  # moves left, out of the image from column 0 within 3 steps
    masks = np.zeros((m, 3, 2, h, w), np.float32)
    masks[:, :, 1] = 1
    score = vfmpc.score_cdna(kernels, masks, np.array([[2.0, 1.0]]), np.array([[2.0, 4.0]]), cost="distance")
    np.testing.assert_allclose(score, [-np.hypot(h - 1, w - 1)])


def test_scores_do_not_build_maps_yet_equal_scores_from_propagated_maps():
    # The last-step score from score_cdna equals the one computed from propagate_cdna's maps.
    kernels, masks, pixels, goals = case(14, m=30)
    maps = vfmpc.propagate_cdna(kernels, masks, pixels).astype(np.float64)
    for options in (dict(cost="logprob"), dict(cost="distance"), dict(cost="logprob", goal_sigma=2.0)):
        got = vfmpc.score_cdna(kernels, masks, pixels, goals, **options)
        want = reference_scores([maps], goals, **options)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_integer_and_list_inputs_for_points_and_weights():
    kernels, masks, pixels, goals = case(15)
    want = vfmpc.score_cdna(kernels, masks, pixels, goals, pixel_weights=np.array([1.0, 2.0, 1.0]))
    got = vfmpc.score_cdna(
        kernels, masks, pixels.tolist(), goals.astype(np.float32), pixel_weights=[1, 2, 1]
    )
    np.testing.assert_allclose(got, want, rtol=1e-6)
    int_pixels = np.array([[6, 8], [0, 16]], dtype=np.int64)
    np.testing.assert_array_equal(
        vfmpc.propagate_cdna(kernels, masks, int_pixels), vfmpc.propagate_cdna(kernels, masks, int_pixels.astype(float))
    )
