"""The CDNA network and its planning interface: shapes, normalisation, the flow operator
against an independent loop implementation and against the Rust propagate_cdna/propagate_dense,
shared-context vs naive prediction, input validation."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import vfmpc
from vfmpc.model import CDNA, CDNAConfig, VideoPredictor, apply_cdna, apply_dna
from vfmpc.model.cdna import ConvLSTMCell, ground_truth_count
from vfmpc.model.predictor import configure_threads


def make_predictor(seed: int = 0, **config) -> VideoPredictor:
    torch.manual_seed(seed)
    config = {"image_size": 16, "width": 0.25, **config}
    model = CDNA(CDNAConfig(**config))
    # Random init gives near-uniform masks; sharpen the heads so the tests see varied flows.
    with torch.no_grad():
        for head in ("kernel_head", "mask_head", "flow_head"):
            if hasattr(model, head):
                getattr(model, head).weight.mul_(20.0)
    return VideoPredictor(model, device="cpu")


def context(rng: np.random.Generator, size: int, m: int, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    images = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    states = rng.normal(size=(2, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, (m, horizon, 2)).astype(np.float32)
    return images, states, actions


def naive_cdna(image: np.ndarray, kernels: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """docs/ARCHITECTURE.md: P'(y,x) = m0·P(y,x) + Σ_c m_c(y,x)·Σ_ij K_c(i,j)·P(y+i−r, x+j−r), zeros outside."""
    ch, h, w = image.shape
    c_count, k, _ = kernels.shape
    r = k // 2
    out = masks[0][None] * image
    for c in range(c_count):
        moved = np.zeros_like(image)
        for i in range(k):
            for j in range(k):
                dy, dx = i - r, j - r
                src = np.zeros_like(image)
                ys, xs = slice(max(0, -dy), min(h, h - dy)), slice(max(0, -dx), min(w, w - dx))
                yt, xt = slice(max(0, dy), min(h, h + dy)), slice(max(0, dx), min(w, w + dx))
                src[:, ys, xs] = image[:, yt, xt]  # src(y, x) = P(y + dy, x + dx)
                moved += kernels[c, i, j] * src
        out = out + masks[c + 1][None] * moved
    return out


@pytest.mark.parametrize("kernel_norm", ["relu", "softmax"])
def test_predict_flows_shapes_and_normalisation(kernel_norm):
    pred = make_predictor(kernel_norm=kernel_norm)
    images, states, actions = context(np.random.default_rng(1), 16, m=5, horizon=4)
    out = pred.predict_flows(images, states, actions)
    assert out.kernels.shape == (5, 4, 5, 5, 5)
    assert out.masks.shape == (5, 4, 6, 16, 16)
    assert out.images.shape == (5, 4, 16, 16, 3)
    assert out.states.shape == (5, 4, 3)
    assert out.flows is None
    for a in (out.kernels, out.masks, out.images, out.states):
        assert a.dtype == np.float32 and a.flags.c_contiguous
    assert (out.kernels >= 0).all()
    np.testing.assert_allclose(out.kernels.sum(axis=(-1, -2)), 1.0, atol=1e-5)
    assert (out.masks >= 0).all()
    np.testing.assert_allclose(out.masks.sum(axis=2), 1.0, atol=1e-5)
    assert out.images.min() >= 0.0 and out.images.max() <= 1.0
    # The flows depend on the sampled actions (the action really enters the network).
    assert np.abs(out.masks[0] - out.masks[1]).max() > 1e-4


def test_predicted_image_is_the_flow_applied_to_the_previous_image():
    pred = make_predictor()
    images, states, actions = context(np.random.default_rng(2), 16, m=3, horizon=3)
    out = pred.predict_flows(images, states, actions)
    prev = images[1].transpose(2, 0, 1).astype(np.float32) / 255.0
    for t in range(3):
        for m in range(3):
            expected = naive_cdna(prev if t == 0 else out.images[m, t - 1].transpose(2, 0, 1),
                                  out.kernels[m, t], out.masks[m, t])
            np.testing.assert_allclose(out.images[m, t].transpose(2, 0, 1), expected, atol=2e-5)


def test_apply_cdna_matches_loop_reference():
    rng = np.random.default_rng(3)
    image = rng.uniform(size=(2, 3, 9, 11)).astype(np.float32)
    kernels = rng.uniform(size=(2, 4, 3, 3)).astype(np.float32)
    kernels /= kernels.sum(axis=(2, 3), keepdims=True)
    masks = rng.uniform(size=(2, 5, 9, 11)).astype(np.float32)
    masks /= masks.sum(axis=1, keepdims=True)
    got = apply_cdna(torch.from_numpy(image), torch.from_numpy(kernels), torch.from_numpy(masks)).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], naive_cdna(image[b], kernels[b], masks[b]), atol=1e-6)


def test_apply_cdna_shifts_with_an_offset_kernel():
    # A kernel with its weight at (i, j) = (r+1, r) reads P(y+1, x): the image moves up one row.
    image = torch.zeros(1, 1, 7, 7)
    image[0, 0, 4, 3] = 1.0
    kernels = torch.zeros(1, 1, 3, 3)
    kernels[0, 0, 2, 1] = 1.0
    masks = torch.zeros(1, 2, 7, 7)
    masks[:, 1] = 1.0
    out = apply_cdna(image, kernels, masks)
    assert out[0, 0, 3, 3] == 1.0 and out.sum() == 1.0


def test_apply_dna_matches_unfolded_patches_with_gradients():
    """The shifted in-place sum against the textbook unfold form, values and gradients, for a
    batch of several samples at the model's kernel size."""
    gen = torch.Generator().manual_seed(7)
    image = torch.rand(3, 3, 9, 8, generator=gen, dtype=torch.float64, requires_grad=True)
    flows = torch.rand(3, 9, 8, 5, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    b, ch, h, w = image.shape
    patches = torch.nn.functional.unfold(image, 5, padding=2).view(b, ch, 25, h, w)
    expected = (patches * flows.reshape(b, h, w, 25).permute(0, 3, 1, 2).unsqueeze(1)).sum(dim=2)
    got = apply_dna(image, flows)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-12)
    upstream = torch.rand(got.shape, generator=gen, dtype=torch.float64)
    grads_got = torch.autograd.grad(got, (image, flows), upstream)
    grads_expected = torch.autograd.grad(expected, (image, flows), upstream)
    for g, e in zip(grads_got, grads_expected):
        torch.testing.assert_close(g, e, atol=1e-12, rtol=1e-12)


def test_apply_dna_matches_loop_reference():
    rng = np.random.default_rng(4)
    image = rng.uniform(size=(1, 2, 6, 5)).astype(np.float32)
    flows = rng.uniform(size=(1, 6, 5, 3, 3)).astype(np.float32)
    got = apply_dna(torch.from_numpy(image), torch.from_numpy(flows)).numpy()
    expected = np.zeros_like(image)
    for y in range(6):
        for x in range(5):
            for i in range(3):
                for j in range(3):
                    sy, sx = y + i - 1, x + j - 1
                    if 0 <= sy < 6 and 0 <= sx < 5:
                        expected[0, :, y, x] += flows[0, y, x, i, j] * image[0, :, sy, sx]
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_rust_operator_reproduces_the_models_images():
    """Propagating every pixel's one-hot map with vfmpc.propagate_cdna and summing the maps
    weighted by the context image (the operator is linear) gives the model's own image."""
    pred = make_predictor(seed=5)
    size, horizon = 16, 3
    images, states, actions = context(np.random.default_rng(5), size, m=2, horizon=horizon)
    out = pred.predict_flows(images, states, actions)
    pixels = np.stack(np.meshgrid(np.arange(size), np.arange(size), indexing="ij"), -1).reshape(-1, 2).astype(np.float64)
    maps = vfmpc.propagate_cdna(out.kernels, out.masks, pixels)  # [M, P, h, w] after H steps
    assert maps.shape == (2, size * size, size, size)
    start = images[1].astype(np.float32) / 255.0  # [h, w, 3]
    values = start.reshape(size * size, 3)  # value of each source pixel, row-major like `pixels`
    composed = np.einsum("mpyx,pc->myxc", maps.astype(np.float64), values.astype(np.float64))
    np.testing.assert_allclose(composed, out.images[:, horizon - 1], atol=2e-5)
    # A shorter horizon gives the intermediate image.
    maps1 = vfmpc.propagate_cdna(np.ascontiguousarray(out.kernels[:, :1]), np.ascontiguousarray(out.masks[:, :1]), pixels)
    composed1 = np.einsum("mpyx,pc->myxc", maps1.astype(np.float64), values.astype(np.float64))
    np.testing.assert_allclose(composed1, out.images[:, 0], atol=2e-5)


def test_rust_operator_matches_model_transform_on_one_hot_images_at_64():
    pred = make_predictor(seed=6, image_size=64)
    images, states, actions = context(np.random.default_rng(6), 64, m=2, horizon=2)
    out = pred.predict_flows(images, states, actions)
    pixels = np.array([[0, 0], [31, 40], [63, 2], [10, 60]], dtype=np.float64)
    maps = vfmpc.propagate_cdna(out.kernels, out.masks, pixels)
    for p, (y, x) in enumerate(pixels.astype(int)):
        onehot = torch.zeros(2, 1, 64, 64)
        onehot[:, 0, y, x] = 1.0
        for t in range(2):
            onehot = apply_cdna(onehot, torch.from_numpy(out.kernels[:, t]), torch.from_numpy(out.masks[:, t]))
        np.testing.assert_allclose(maps[:, p], onehot[:, 0].numpy(), atol=1e-6)


def test_dna_variant_predicts_dense_flows_equal_to_propagate_dense():
    pred = make_predictor(seed=7, transform="dna")
    size = 16
    images, states, actions = context(np.random.default_rng(7), size, m=2, horizon=2)
    out = pred.predict_flows(images, states, actions)
    assert out.kernels is None and out.masks is None
    assert out.flows.shape == (2, 2, size, size, 5, 5) and out.flows.flags.c_contiguous
    np.testing.assert_allclose(out.flows.sum(axis=(-1, -2)), 1.0, atol=1e-5)
    pixels = np.stack(np.meshgrid(np.arange(size), np.arange(size), indexing="ij"), -1).reshape(-1, 2).astype(np.float64)
    maps = vfmpc.propagate_dense(out.flows, pixels)
    values = (images[1].astype(np.float64) / 255.0).reshape(size * size, 3)
    composed = np.einsum("mpyx,pc->myxc", maps.astype(np.float64), values)
    np.testing.assert_allclose(composed, out.images[:, 1], atol=2e-5)


@pytest.mark.parametrize("transform", ["cdna", "dna"])
def test_shared_context_equals_naive_batch(transform):
    pred = make_predictor(seed=8, transform=transform)
    images, states, actions = context(np.random.default_rng(8), 16, m=7, horizon=3)
    shared = pred.predict_flows(images, states, actions, share_context=True)
    naive = pred.predict_flows(images, states, actions, share_context=False)
    for name in ("images", "states", "kernels", "masks", "flows"):
        a, b = getattr(shared, name), getattr(naive, name)
        if a is None:
            assert b is None
        else:
            np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4)


def test_lstm_cell_with_a_shared_state_equals_the_state_repeated():
    torch.manual_seed(3)
    cell = ConvLSTMCell(4, 6)
    x = torch.randn(5, 4, 8, 8)
    h, c = torch.randn(1, 6, 8, 8), torch.randn(1, 6, 8, 8)
    split_h, (_, split_c) = cell(x, (h, c), shared_state=True)
    full_h, (_, full_c) = cell(x, (h.expand(5, -1, -1, -1), c.expand(5, -1, -1, -1)))
    torch.testing.assert_close(split_h, full_h, atol=1e-6, rtol=0)
    torch.testing.assert_close(split_c, full_c, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="shared_state"):
        cell(x, (h.expand(2, -1, -1, -1), c.expand(2, -1, -1, -1)), shared_state=True)


def test_each_sample_is_independent_of_the_others():
    pred = make_predictor(seed=9)
    images, states, actions = context(np.random.default_rng(9), 16, m=4, horizon=2)
    batch = pred.predict_flows(images, states, actions)
    single = pred.predict_flows(images, states, actions[2:3])
    np.testing.assert_allclose(batch.masks[2], single.masks[0], atol=1e-5)
    np.testing.assert_allclose(batch.images[2], single.images[0], atol=1e-5)


def test_predict_flows_rejects_bad_input():
    pred = make_predictor()
    images, states, actions = context(np.random.default_rng(10), 16, m=2, horizon=2)
    with pytest.raises(ValueError, match="context_images"):
        pred.predict_flows(images[:1], states, actions)
    with pytest.raises(TypeError, match="context_images"):
        pred.predict_flows(images.astype(np.float32), states, actions)
    with pytest.raises(ValueError, match="context_states"):
        pred.predict_flows(images, states[:, :2], actions)
    with pytest.raises(ValueError, match="actions"):
        pred.predict_flows(images, states, actions[..., :1])
    with pytest.raises(ValueError, match="actions"):
        pred.predict_flows(images, states, actions[:0])
    bad = actions.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="actions"):
        pred.predict_flows(images, states, bad)
    with pytest.raises(TypeError, match="actions"):
        pred.predict_flows(images, states, actions.tolist())
    # float64 actions are accepted (converted)
    assert pred.predict_flows(images, states, actions.astype(np.float64)).masks.dtype == np.float32


def test_config_validation():
    with pytest.raises(ValueError, match="image_size"):
        CDNAConfig(image_size=60)
    with pytest.raises(ValueError, match="kernel_size"):
        CDNAConfig(kernel_size=4)
    with pytest.raises(ValueError, match="transform"):
        CDNAConfig(transform="stp")
    with pytest.raises(ValueError, match="unknown keys"):
        CDNAConfig.from_dict({"image_size": 64, "colour": 1})
    cfg = CDNAConfig(image_size=32, width=0.5)
    assert CDNAConfig.from_json(cfg.to_json()) == cfg
    assert cfg.lstm_widths == (16, 16, 32, 32, 64, 32, 16)


def test_scheduled_sampling_schedule():
    # Finn et al.: round(B · k / (k + exp(i / k)))
    assert ground_truth_count(16, 0, 400.0) == round(16 * 400 / 401)
    assert ground_truth_count(16, 2400, 400.0) == round(16 * 400 / (400 + np.exp(6)))
    assert ground_truth_count(16, 10**6, 400.0) == 0
    assert ground_truth_count(16, 10**6, float("inf")) == 16
    counts = [ground_truth_count(32, i, 300.0) for i in range(0, 5000, 250)]
    assert counts == sorted(counts, reverse=True)


def test_threads_follow_vfmpc_threads(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("VFMPC_THREADS", "1")
        assert configure_threads() == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("VFMPC_THREADS", "zero")
        with pytest.raises(ValueError, match="VFMPC_THREADS"):
            configure_threads()
    finally:
        torch.set_num_threads(before)
