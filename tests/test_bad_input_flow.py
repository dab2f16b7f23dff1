"""Every bad input of propagate_* / score_* raises ValueError or TypeError naming the
argument; random shapes and values never crash the process."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import vfmpc

M, H, C, K, IMG_H, IMG_W = 3, 2, 2, 3, 8, 9


def good_cdna():
    rng = np.random.default_rng(0)
    kernels = rng.random((M, H, C, K, K), dtype=np.float32)
    masks = rng.random((M, H, C + 1, IMG_H, IMG_W), dtype=np.float32)
    return dict(kernels=kernels, masks=masks, pixels=np.array([[4.0, 4.0]]), goals=np.array([[5.0, 5.0]]))


def good_dense():
    rng = np.random.default_rng(1)
    flows = rng.random((M, H, IMG_H, IMG_W, K, K), dtype=np.float32)
    return dict(flows=flows, pixels=np.array([[4.0, 4.0]]), goals=np.array([[5.0, 5.0]]))


def with_value(array: np.ndarray, index, value) -> np.ndarray:
    array = array.copy()
    array[index] = value
    return array


f32 = np.float32
# (name, argument changes, expected exception, argument named in the message)
CDNA_CASES = [
    ("kernels list", lambda a: dict(kernels=a["kernels"].tolist()), TypeError, "kernels"),
    ("kernels float64", lambda a: dict(kernels=a["kernels"].astype(np.float64)), TypeError, "kernels"),
    ("kernels float16", lambda a: dict(kernels=a["kernels"].astype(np.float16)), TypeError, "kernels"),
    ("masks int32", lambda a: dict(masks=a["masks"].astype(np.int32)), TypeError, "masks"),
    ("masks None", lambda a: dict(masks=None), TypeError, "masks"),
    ("kernels rank 4", lambda a: dict(kernels=a["kernels"][0]), ValueError, "kernels"),
    ("masks rank 6", lambda a: dict(masks=a["masks"][None]), ValueError, "masks"),
    ("M mismatch", lambda a: dict(masks=a["masks"][:2]), ValueError, "masks"),
    ("H mismatch", lambda a: dict(masks=a["masks"][:, :1]), ValueError, "masks"),
    ("C mismatch", lambda a: dict(masks=a["masks"][:, :, :2]), ValueError, "masks"),
    ("even k", lambda a: dict(kernels=np.ones((M, H, C, 4, 4), f32)), ValueError, "kernels"),
    ("non-square k", lambda a: dict(kernels=np.ones((M, H, C, 3, 5), f32)), ValueError, "kernels"),
    ("C = 0", lambda a: dict(kernels=np.ones((M, H, 0, 3, 3), f32), masks=a["masks"][:, :, :1]), ValueError, "kernels"),
    ("H = 0", lambda a: dict(kernels=a["kernels"][:, :0], masks=a["masks"][:, :0]), ValueError, "kernels"),
    ("empty image", lambda a: dict(masks=a["masks"][..., :0, :]), ValueError, "masks"),
    ("NaN in kernels", lambda a: dict(kernels=with_value(a["kernels"], (2, 1, 0, 0, 2), np.nan)), ValueError, "kernels"),
    ("inf in kernels", lambda a: dict(kernels=with_value(a["kernels"], (0, 0, 1, 1, 1), np.inf)), ValueError, "kernels"),
    ("NaN in masks", lambda a: dict(masks=with_value(a["masks"], (1, 0, 2, 4, 5), np.nan)), ValueError, "masks"),
    ("-inf in masks", lambda a: dict(masks=with_value(a["masks"], (2, 1, 0, 3, 3), -np.inf)), ValueError, "masks"),
    ("NaN pixel", lambda a: dict(pixels=np.array([[np.nan, 1.0]])), ValueError, "pixels"),
    ("inf pixel", lambda a: dict(pixels=np.array([[1.0, np.inf]])), ValueError, "pixels"),
    ("pixel row < 0", lambda a: dict(pixels=np.array([[-0.5, 1.0]])), ValueError, "pixels"),
    ("pixel row > h-1", lambda a: dict(pixels=np.array([[IMG_H - 0.5, 1.0]])), ValueError, "pixels"),
    ("pixel col > w-1", lambda a: dict(pixels=np.array([[1.0, IMG_W]])), ValueError, "pixels"),
    ("pixels [P, 3]", lambda a: dict(pixels=np.zeros((1, 3))), ValueError, "pixels"),
    ("pixels 1-D", lambda a: dict(pixels=np.zeros(2)), ValueError, "pixels"),
    ("no pixels", lambda a: dict(pixels=np.zeros((0, 2)), goals=np.zeros((0, 2))), ValueError, "pixels"),
    ("pixels bool", lambda a: dict(pixels=np.ones((1, 2), bool)), TypeError, "pixels"),
    ("pixels complex", lambda a: dict(pixels=np.ones((1, 2), complex)), TypeError, "pixels"),
    ("pixels strings", lambda a: dict(pixels=[["a", "b"]]), TypeError, "pixels"),
]
SCORE_CASES = [
    ("goal count", lambda a: dict(goals=np.array([[1.0, 1.0], [2.0, 2.0]])), ValueError, "goals"),
    ("goal outside", lambda a: dict(goals=np.array([[1.0, -1.0]])), ValueError, "goals"),
    ("goal NaN", lambda a: dict(goals=np.array([[np.nan, 1.0]])), ValueError, "goals"),
    ("goals [P, 1]", lambda a: dict(goals=np.array([[1.0]])), ValueError, "goals"),
    ("unknown cost", lambda a: dict(cost="l2"), ValueError, "cost"),
    ("cost not a str", lambda a: dict(cost=3), TypeError, "cost"),
    ("eps = 0", lambda a: dict(eps=0.0), ValueError, "eps"),
    ("eps < 0", lambda a: dict(eps=-1e-9), ValueError, "eps"),
    ("eps NaN", lambda a: dict(eps=float("nan")), ValueError, "eps"),
    ("eps inf", lambda a: dict(eps=float("inf")), ValueError, "eps"),
    ("eps str", lambda a: dict(eps="small"), TypeError, "eps"),
    ("goal_sigma < 0", lambda a: dict(goal_sigma=-1.0), ValueError, "goal_sigma"),
    ("goal_sigma NaN", lambda a: dict(goal_sigma=float("nan")), ValueError, "goal_sigma"),
    ("goal_sigma with distance", lambda a: dict(cost="distance", goal_sigma=1.0), ValueError, "goal_sigma"),
    ("pixel_weights length", lambda a: dict(pixel_weights=[1.0, 1.0]), ValueError, "pixel_weights"),
    ("pixel_weights negative", lambda a: dict(pixel_weights=[-1.0]), ValueError, "pixel_weights"),
    ("pixel_weights NaN", lambda a: dict(pixel_weights=[np.nan]), ValueError, "pixel_weights"),
    ("pixel_weights 2-D", lambda a: dict(pixel_weights=[[1.0]]), ValueError, "pixel_weights"),
    ("pixel_weights str", lambda a: dict(pixel_weights=["x"]), TypeError, "pixel_weights"),
    ("step_weights length", lambda a: dict(step_weights=[1.0]), ValueError, "step_weights"),
    ("step_weights negative", lambda a: dict(step_weights=[1.0, -0.1]), ValueError, "step_weights"),
    ("step_weights inf", lambda a: dict(step_weights=[1.0, np.inf]), ValueError, "step_weights"),
]
DENSE_CASES = [
    ("flows float64", lambda a: dict(flows=a["flows"].astype(np.float64)), TypeError, "flows"),
    ("flows tuple", lambda a: dict(flows=(1.0, 2.0)), TypeError, "flows"),
    ("flows rank 5", lambda a: dict(flows=a["flows"][0]), ValueError, "flows"),
    ("flows even k", lambda a: dict(flows=np.ones((M, H, IMG_H, IMG_W, 2, 2), f32)), ValueError, "flows"),
    ("flows non-square", lambda a: dict(flows=np.ones((M, H, IMG_H, IMG_W, 3, 1), f32)), ValueError, "flows"),
    ("flows H = 0", lambda a: dict(flows=a["flows"][:, :0]), ValueError, "flows"),
    ("NaN in flows", lambda a: dict(flows=with_value(a["flows"], (1, 1, 4, 4, 1, 1), np.nan)), ValueError, "flows"),
    ("inf in flows", lambda a: dict(flows=with_value(a["flows"], (0, 0, 3, 5, 2, 0), np.inf)), ValueError, "flows"),
    ("pixel outside", lambda a: dict(pixels=np.array([[IMG_H, 0.0]])), ValueError, "pixels"),
]


def ids(cases):
    return [c[0] for c in cases]


def check(call, exc, arg):
    with pytest.raises(exc) as info:
        call()
    assert arg in str(info.value), f"message does not name {arg!r}: {info.value}"


@pytest.mark.parametrize("name,change,exc,arg", CDNA_CASES, ids=ids(CDNA_CASES))
def test_propagate_cdna_rejects(name, change, exc, arg):
    args = good_cdna()
    args.update(change(args))
    check(lambda: vfmpc.propagate_cdna(args["kernels"], args["masks"], args["pixels"]), exc, arg)


@pytest.mark.parametrize("name,change,exc,arg", CDNA_CASES + SCORE_CASES, ids=ids(CDNA_CASES + SCORE_CASES))
def test_score_cdna_rejects(name, change, exc, arg):
    args = good_cdna()
    args.update(change(args))
    if len(args["goals"]) == 1 and len(args["pixels"]) != 1 and name != "goal count":
        args["goals"] = np.zeros_like(np.asarray(args["pixels"], dtype=float))
    check(lambda: vfmpc.score_cdna(**args), exc, arg)


@pytest.mark.parametrize("name,change,exc,arg", DENSE_CASES + SCORE_CASES, ids=ids(DENSE_CASES + SCORE_CASES))
def test_dense_rejects(name, change, exc, arg):
    args = good_dense()
    args.update(change(args))
    check(lambda: vfmpc.score_dense(**args), exc, arg)
    if name in ids(DENSE_CASES):
        check(lambda: vfmpc.propagate_dense(args["flows"], args["pixels"]), exc, arg)


def test_good_inputs_work():
    # The baseline the cases above modify is itself valid.
    assert vfmpc.score_cdna(**good_cdna()).shape == (M,)
    assert vfmpc.score_dense(**good_dense()).shape == (M,)
    assert vfmpc.propagate_cdna(*(good_cdna()[k] for k in ("kernels", "masks", "pixels"))).shape == (M, 1, IMG_H, IMG_W)


def test_nan_outside_every_support_window_is_never_read():
    # Only the values inside the support windows influence the result, and only those are
    # read (and checked); a NaN elsewhere changes nothing.
    args = good_cdna()
    far = with_value(args["masks"], (0, 0, 1, 0, 8), np.nan)  # > 2 steps * r = 2 from (4, 4)
    np.testing.assert_array_equal(vfmpc.score_cdna(**{**args, "masks": far}), vfmpc.score_cdna(**args))


def test_readonly_arrays_are_accepted():
    args = good_cdna()
    for key in ("kernels", "masks"):
        args[key].setflags(write=False)
    assert np.all(np.isfinite(vfmpc.score_cdna(**args)))


# Each strategy is mostly valid, so that many examples compute and some fail on one point.
counts = st.sampled_from([1, 2, 3, 4, 0])
sizes = st.sampled_from([1, 2, 3, 5, 7, 0])
values = st.sampled_from([0.0, 0.5, 1.0, -1.0, np.nan, np.inf, 1e30, 1e-30])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m=st.integers(0, 10), steps=counts, c=counts, k=st.sampled_from([1, 3, 5, 3, 2]), h=sizes, w=sizes,
    extra_mask_c=st.sampled_from([1, 1, 1, 1, 0, 2]), n_pix=st.sampled_from([1, 2, 3, 0]),
    coords=st.lists(st.floats(0, 1), min_size=12, max_size=12),
    bad_coord=st.sampled_from([None, None, None, np.nan, -0.1, 1.05]), fill=values,
    cost=st.sampled_from(["logprob", "distance", "logprob", "bogus"]), sigma=st.sampled_from([0.0, 0.0, 1.0, -1.0]),
    dense=st.booleans(), seed=st.integers(0, 2**16),
)
def test_random_shapes_and_values_never_crash(m, steps, c, k, h, w, extra_mask_c, n_pix, coords, bad_coord, fill, cost, sigma, dense, seed):
    rng = np.random.default_rng(seed)
    if bad_coord is not None:
        coords[seed % 12] = bad_coord
    scale = np.array([max(h - 1, 0), max(w - 1, 0)], dtype=float)
    pixels = (np.array(coords[: 2 * n_pix]).reshape(n_pix, 2) * scale).round(1)
    goals = (np.array(coords[6 : 6 + 2 * n_pix]).reshape(n_pix, 2) * scale).round(1)
    try:
        if dense:
            flows = rng.random((m, steps, h, w, k, k), dtype=np.float32)
            if flows.size:
                flows.flat[rng.integers(flows.size)] = fill
            maps = vfmpc.propagate_dense(flows, pixels)
            scores = vfmpc.score_dense(flows, pixels, goals, cost=cost, goal_sigma=sigma)
        else:
            kernels = rng.random((m, steps, c, k, k), dtype=np.float32)
            masks = rng.random((m, steps, c + extra_mask_c, h, w), dtype=np.float32)
            if masks.size:
                masks.flat[rng.integers(masks.size)] = fill
            maps = vfmpc.propagate_cdna(kernels, masks, pixels)
            scores = vfmpc.score_cdna(kernels, masks, pixels, goals, cost=cost, goal_sigma=sigma)
    except (ValueError, TypeError) as error:
        event(f"rejected: {type(error).__name__}")
        return
    event("computed")
    assert maps.shape == (m, n_pix, h, w) and maps.dtype == np.float32
    assert scores.shape == (m,) and scores.dtype == np.float64
