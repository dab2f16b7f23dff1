"""Flow propagation (vfmpc.propagate_cdna / propagate_dense) against independent torch
float64 references that propagate full images: F.conv2d cross-correlation + mask mix for
CDNA, F.unfold for the dense form. They never use a support window, so agreement also
shows the windowed kernel is exact."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import vfmpc
from reference_maps import initial_maps

# --- independent references (also used by test_score_reference.py) ------------------------


def torch_cdna_steps(kernels: np.ndarray, masks: np.ndarray, pixels: np.ndarray) -> list[np.ndarray]:
    """Full-image CDNA propagation in float64: the maps [M, P, h, w] after every step."""
    m, steps, c, k, _ = kernels.shape
    h, w = masks.shape[-2:]
    start = torch.from_numpy(initial_maps(pixels, h, w))
    x = start[:, None].expand(-1, m, -1, -1).contiguous()  # [P, M, h, w]: batch P, channels M
    kern = torch.from_numpy(kernels.astype(np.float64))
    mask = torch.from_numpy(masks.astype(np.float64))
    out = []
    for t in range(steps):
        weight = kern[:, t].reshape(m * c, 1, k, k)  # per-sample kernels: groups = M
        q = F.conv2d(x, weight, padding=k // 2, groups=m).reshape(len(pixels), m, c, h, w)
        x = mask[None, :, t, 0] * x + (mask[None, :, t, 1:] * q).sum(2)
        out.append(x.permute(1, 0, 2, 3).numpy().copy())
    return out


def torch_dense_steps(flows: np.ndarray, pixels: np.ndarray) -> list[np.ndarray]:
    """Full-image dense-flow propagation via F.unfold in float64, after every step."""
    m, steps, h, w, k, _ = flows.shape
    n_pix = len(pixels)
    x = torch.from_numpy(initial_maps(pixels, h, w))[None].expand(m, -1, -1, -1)
    f = torch.from_numpy(flows.astype(np.float64)).reshape(m, steps, h * w, k * k)
    out = []
    for t in range(steps):
        patches = F.unfold(x.reshape(m * n_pix, 1, h, w), k, padding=k // 2)  # [M*P, k*k, h*w]
        patches = patches.reshape(m, n_pix, k * k, h * w)
        x = torch.einsum("mpqn,mnq->mpn", patches, f[:, t]).reshape(m, n_pix, h, w)
        out.append(x.numpy().copy())
    return out


def random_cdna(rng: np.random.Generator, m: int, steps: int, c: int, k: int, h: int, w: int):
    """Normalised kernels (>= 0, sum 1) and softmax masks, float32."""
    kernels = rng.random((m, steps, c, k, k), dtype=np.float32) + 0.01
    kernels /= kernels.sum(axis=(-1, -2), keepdims=True)
    logits = rng.normal(size=(m, steps, c + 1, h, w)).astype(np.float32)
    masks = np.exp(logits) / np.exp(logits).sum(axis=2, keepdims=True)
    return kernels, masks.astype(np.float32)


def random_dense(rng: np.random.Generator, m: int, steps: int, k: int, h: int, w: int):
    """Per-position kernels >= 0 summing to 1, float32 [M, H, h, w, k, k]."""
    flows = rng.random((m, steps, h, w, k, k), dtype=np.float32) + 0.01
    return (flows / flows.sum(axis=(-1, -2), keepdims=True)).astype(np.float32)


def corner_and_border_pixels(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    fixed = [
        (0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1),            # corners
        (0, w // 2), (h // 2, w - 1), (h - 1, w / 3), (h / 2, 0),  # borders (some fractional)
        (h - 1.5, w - 1), (0.25, 0.75),                             # fractional near edges
    ]
    interior = np.column_stack([rng.uniform(0, h - 1, 3), rng.uniform(0, w - 1, 3)])
    return np.vstack([np.array(fixed, dtype=np.float64), interior])


# --- tests ---------------------------------------------------------------------------------

CDNA_CASES = [  # (M, H, C, k, h, w)
    (1, 1, 1, 3, 5, 5),
    (3, 2, 2, 3, 9, 13),
    (9, 3, 5, 5, 16, 12),
    (17, 4, 3, 5, 11, 20),
    (5, 2, 4, 7, 10, 10),
    (8, 3, 9, 3, 12, 9),    # C > 8: the generic-channel path
    (2, 5, 2, 7, 6, 8),     # support window covers the whole image
    (4, 2, 3, 1, 7, 5),     # k = 1
]


@pytest.mark.parametrize("m,steps,c,k,h,w", CDNA_CASES)
def test_cdna_matches_torch_conv2d(m, steps, c, k, h, w):
    rng = np.random.default_rng(1000 + m * 31 + k)
    kernels, masks = random_cdna(rng, m, steps, c, k, h, w)
    pixels = corner_and_border_pixels(h, w, rng)
    got = vfmpc.propagate_cdna(kernels, masks, pixels)
    want = torch_cdna_steps(kernels, masks, pixels)[-1]
    assert got.dtype == np.float32 and got.shape == (m, len(pixels), h, w)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize("m,steps,k,h,w", [(1, 1, 3, 6, 6), (4, 3, 3, 9, 14), (10, 2, 5, 12, 8), (3, 2, 7, 10, 11)])
def test_dense_matches_torch_unfold(m, steps, k, h, w):
    rng = np.random.default_rng(2000 + m + k)
    flows = random_dense(rng, m, steps, k, h, w)
    pixels = corner_and_border_pixels(h, w, rng)
    got = vfmpc.propagate_dense(flows, pixels)
    want = torch_dense_steps(flows, pixels)[-1]
    assert got.dtype == np.float32 and got.shape == (m, len(pixels), h, w)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_unnormalised_and_negative_values_are_propagated_exactly():
    # The operator is linear; nothing assumes kernels or masks are normalised.
    rng = np.random.default_rng(3)
    kernels = rng.normal(size=(6, 3, 2, 5, 5)).astype(np.float32)
    masks = rng.normal(size=(6, 3, 3, 13, 10)).astype(np.float32)
    pixels = np.array([[6.0, 4.5], [12.0, 0.0]])
    got = vfmpc.propagate_cdna(kernels, masks, pixels)
    want = torch_cdna_steps(kernels, masks, pixels)[-1]
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max(), rtol=0)


def test_zero_outside_the_support_window():
    rng = np.random.default_rng(4)
    kernels, masks = random_cdna(rng, 3, 2, 2, 3, 20, 20)
    maps = vfmpc.propagate_cdna(kernels, masks, np.array([[10.0, 10.0]]))
    inside = np.zeros((20, 20), bool)
    inside[8:13, 8:13] = True  # one-hot grown by r = 1 per step, 2 steps
    assert np.all(maps[:, 0][:, ~inside] == 0)
    assert np.all(maps[:, 0][:, inside] > 0)


def test_probabilities_stay_in_unit_interval():
    # Masks are a convex combination and kernels sum to 1, so every P'(y,x) is a convex
    # combination of (zero-padded) values in [0, 1].
    rng = np.random.default_rng(5)
    kernels, masks = random_cdna(rng, 12, 4, 3, 5, 15, 15)
    maps = vfmpc.propagate_cdna(kernels, masks, corner_and_border_pixels(15, 15, rng))
    assert maps.min() >= 0 and maps.max() <= 1 + 1e-6
    flows = random_dense(rng, 6, 3, 3, 9, 9)
    dense = vfmpc.propagate_dense(flows, corner_and_border_pixels(9, 9, rng))
    assert dense.min() >= 0 and dense.max() <= 1 + 1e-6


def test_identity_and_uniform_masks_conserve_mass_in_the_interior():
    rng = np.random.default_rng(6)
    m, steps, c, k, h, w = 4, 3, 2, 5, 32, 32
    kernels, _ = random_cdna(rng, m, steps, c, k, h, w)
    pixels = np.array([[16.0, 16.0], [15.5, 14.25]])
    # Spatially constant masks: the step is a convex mix of mass-preserving convolutions.
    masks = np.full((m, steps, c + 1, h, w), 1.0 / (c + 1), dtype=np.float32)
    total = vfmpc.propagate_cdna(kernels, masks, pixels).sum(axis=(2, 3))
    np.testing.assert_allclose(total, 1.0, atol=1e-5)
    # All weight on mask channel 0: nothing moves.
    masks[:] = 0
    masks[:, :, 0] = 1
    np.testing.assert_array_equal(
        vfmpc.propagate_cdna(kernels, masks, pixels), np.repeat(initial_maps(pixels, h, w)[None], m, 0).astype(np.float32)
    )
    # Mass that leaves through the border is lost, never created.
    corner = vfmpc.propagate_cdna(kernels, np.full_like(masks, 1.0 / (c + 1)), np.array([[0.0, 0.0]]))
    assert np.all(corner.sum(axis=(2, 3)) < 1)


def test_single_kernel_shift_moves_the_pixel():
    # A kernel with its 1 at (i, j) reads P(y+i−r, x+j−r): the mass moves by (r−i, r−j).
    m, k, h, w = 1, 3, 7, 7
    kernels = np.zeros((m, 2, 1, k, k), np.float32)
    kernels[0, :, 0, 0, 2] = 1  # i = 0, j = 2: move by (+1, −1) per step
    masks = np.zeros((m, 2, 2, h, w), np.float32)
    masks[:, :, 1] = 1
    maps = vfmpc.propagate_cdna(kernels, masks, np.array([[2.0, 4.0]]))
    expected = np.zeros((h, w), np.float32)
    expected[4, 2] = 1
    np.testing.assert_array_equal(maps[0, 0], expected)


def test_non_contiguous_inputs_are_copied_and_give_the_same_result():
    rng = np.random.default_rng(7)
    kernels, masks = random_cdna(rng, 6, 2, 3, 3, 10, 12)
    pixels = np.array([[3.0, 4.0], [9.0, 11.0]])
    want = vfmpc.propagate_cdna(kernels, masks, pixels)
    k_f = np.asfortranarray(kernels)
    m_strided = np.stack([masks, masks], axis=1)[:, 0]  # every other sample slot
    assert not k_f.flags.c_contiguous and not m_strided.flags.c_contiguous
    np.testing.assert_array_equal(vfmpc.propagate_cdna(k_f, m_strided, pixels), want)
    flows = random_dense(rng, 3, 2, 3, 6, 7)
    np.testing.assert_array_equal(
        vfmpc.propagate_dense(flows.transpose(0, 1, 2, 3, 5, 4).copy().transpose(0, 1, 2, 3, 5, 4), pixels[:1]),
        vfmpc.propagate_dense(flows, pixels[:1]),
    )


def test_results_do_not_depend_on_thread_count():
    rng = np.random.default_rng(8)
    kernels, masks = random_cdna(rng, 37, 3, 5, 5, 24, 24)
    pixels = np.array([[5.0, 6.0], [20.5, 3.0], [12.0, 12.0]])
    goals = np.array([[7.0, 8.0], [18.0, 4.0], [12.0, 13.0]])
    before = vfmpc.num_threads()
    try:
        vfmpc.set_num_threads(1)
        maps1 = vfmpc.propagate_cdna(kernels, masks, pixels)
        s1 = vfmpc.score_cdna(kernels, masks, pixels, goals)
        vfmpc.set_num_threads(2)
        assert vfmpc.num_threads() == 2
        np.testing.assert_array_equal(vfmpc.propagate_cdna(kernels, masks, pixels), maps1)
        np.testing.assert_array_equal(vfmpc.score_cdna(kernels, masks, pixels, goals), s1)
    finally:
        vfmpc.set_num_threads(before)


def test_zero_samples_give_empty_results():
    kernels = np.zeros((0, 2, 1, 3, 3), np.float32)
    masks = np.zeros((0, 2, 2, 5, 5), np.float32)
    assert vfmpc.propagate_cdna(kernels, masks, [[1, 1]]).shape == (0, 1, 5, 5)
    assert vfmpc.score_cdna(kernels, masks, [[1, 1]], [[2, 2]]).shape == (0,)


def test_gil_is_released_during_the_kernel():
    # While one thread is inside score_cdna, another Python thread must keep running. With
    # the GIL held, the spinner could only run right before entering or right after
    # leaving the call (at a GIL switch), never in the middle of it.
    m, steps, c, k, h, w = 800, 8, 5, 5, 48, 48  # long enough (>20 ms) even on a quiet machine
    kernels = np.full((m, steps, c, k, k), 1.0 / (k * k), np.float32)
    masks = np.full((m, steps, c + 1, h, w), 1.0 / (c + 1), np.float32)
    pixels = np.array([[24.0, 24.0], [20.0, 26.0], [27.0, 21.0]])
    goals = pixels + 1
    ticks: list[float] = []
    stop = threading.Event()
    calls: list[tuple[float, float]] = []

    def spin():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0)

    before = vfmpc.num_threads()
    vfmpc.set_num_threads(1)
    spinner = threading.Thread(target=spin)
    spinner.start()
    try:
        for _ in range(3):
            t0 = time.perf_counter()
            vfmpc.score_cdna(kernels, masks, pixels, goals)
            calls.append((t0, time.perf_counter()))
    finally:
        stop.set()
        spinner.join()
        vfmpc.set_num_threads(before)
    stamps = np.array(ticks)
    in_middle = [
        np.count_nonzero((stamps > t0 + (t1 - t0) / 4) & (stamps < t0 + 3 * (t1 - t0) / 4)) for t0, t1 in calls
    ]
    assert max(t1 - t0 for t0, t1 in calls) > 0.02, "call too short to tell"
    assert max(in_middle) > 0


def test_large_inputs_take_the_prefetching_path_and_agree_with_small_calls():
    # Mask arrays above 32 MiB are read through the prefetch queue; results must equal
    # those of the same samples scored in small (cache-resident, no prefetch) batches.
    rng = np.random.default_rng(10)
    m, steps, c, k, h, w = 144, 3, 5, 5, 64, 64
    kernels, masks = random_cdna(rng, m, steps, c, k, h, w)
    assert masks.nbytes > 32 << 20
    pixels = np.array([[20.0, 30.0], [40.5, 10.0], [63.0, 0.0]])
    goals = np.array([[22.0, 33.0], [38.0, 12.0], [60.0, 2.5]])
    whole = vfmpc.score_cdna(kernels, masks, pixels, goals, cost="distance")
    maps = vfmpc.propagate_cdna(kernels, masks, pixels)
    for lo in range(0, m, 48):
        part = slice(lo, lo + 48)
        np.testing.assert_array_equal(whole[part], vfmpc.score_cdna(kernels[part], masks[part], pixels, goals, cost="distance"))
        np.testing.assert_array_equal(maps[part], vfmpc.propagate_cdna(kernels[part], masks[part], pixels))
    flows = rng.random((44, 2, 64, 64, 5, 5), dtype=np.float32) / 25
    assert flows.nbytes > 32 << 20
    dense = vfmpc.propagate_dense(flows, pixels)
    np.testing.assert_array_equal(dense[:8], vfmpc.propagate_dense(flows[:8], pixels))
